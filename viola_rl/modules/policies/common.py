"""What every policy builder shares: the GMM ``ProbabilisticActor`` around a body, the module that runs a
per-step observation net, and :func:`find_module`.

Every actor reads the same (B, T) training batch (see docs/architecture.md) and writes per-step GMM parameters
``loc`` (B, T, M, A), ``scale`` (B, T, M, A), ``logits`` (B, T, M) and an ``action`` (B, T, A), so one loss
(:class:`viola_rl.objectives.ViolaBCLoss`) serves all of them.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor

from viola_rl.modules.config import PolicyConfig
from viola_rl.modules.encoder import EMBEDDING_KEY, OBS_KEYS
from viola_rl.modules.gmm import GMM, GMMHead

__all__ = ["ObsModule", "find_module", "gmm_actor"]


def gmm_actor(
    body: TensorDictModuleBase, in_dim: int, config: PolicyConfig, hidden: tuple[int, ...]
) -> ProbabilisticActor:
    """``body`` (writes the embedding) -> MLP(``hidden``) -> ``num_modes``-mode GMM over ``action_dim``."""
    head = TensorDictModule(
        GMMHead(in_dim, config.action_dim, num_modes=config.num_modes, hidden=hidden, min_std=config.min_std),
        in_keys=[EMBEDDING_KEY],
        out_keys=["loc", "scale", "logits"],
    )
    spec = Bounded(-torch.ones(config.action_dim), torch.ones(config.action_dim), (config.action_dim,))
    return ProbabilisticActor(
        TensorDictSequential(body, head),
        in_keys=["loc", "scale", "logits"],
        out_keys=["action"],
        spec=spec,
        distribution_class=GMM,
        default_interaction_type=InteractionType.RANDOM,
    )


class ObsModule(TensorDictModuleBase):
    """Runs a per-step net on the observation keys (and ``mask`` if present) and writes the embedding."""

    def __init__(self, net: nn.Module, pass_mask: bool) -> None:
        super().__init__()
        self.net, self.pass_mask = net, pass_mask
        self.in_keys, self.out_keys = list(OBS_KEYS), [EMBEDDING_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        args = [tensordict.get(k) for k in OBS_KEYS]
        kwargs = {"mask": tensordict.get("mask", None)} if self.pass_mask else {}
        tensordict.set(EMBEDDING_KEY, self.net(*args, **kwargs))
        return tensordict


def find_module(root: nn.Module, cls: type) -> nn.Module:
    """The first submodule of ``root`` that is an instance of ``cls`` (e.g. the encoder inside an actor)."""
    for m in root.modules():
        if isinstance(m, cls):
            return m
    raise LookupError(f"no {cls.__name__} inside {type(root).__name__}")
