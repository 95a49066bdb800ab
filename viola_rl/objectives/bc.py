"""GMM negative log-likelihood over every predicted step of a (B, T) window, with the padding mask.

Why not ``torchrl.objectives.BCLoss`` (0.15)? It would compute the right NLL (it takes the NLL path for actors
writing ``loc``/``scale``/``logits`` and its ``loss_mask_key`` could point at our ``mask``, True = real), but
its ``forward`` first runs the whole actor (sampling an action) and then calls ``actor.get_dist(td)``, which
runs the modules again: every training step would run the two ResNets and the transformer twice. This loss
reads the expert action, runs the network once through ``get_dist`` (parameters only, no sample) and reduces
the NLL over the real steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

__all__ = ["ViolaBCLoss"]


class ViolaBCLoss(LossModule):
    """``loss_bc`` = mean over real (B, T) steps of ``-log pi(a_t | o_<=t)``.

    Args:
        actor_network: a ``ProbabilisticActor`` whose distribution has batch shape (B, T) (any of
            :mod:`viola_rl.modules.policies`' builders).

    Output TensorDict: ``loss_bc`` (scalar, the one to optimise), and detached metrics ``nll_last`` (the last
    step's NLL, the one that acts) and ``action_mse`` (deterministic sample vs demo action, real steps).
    Keys (``set_keys``): ``action`` (B, T, A) demo actions, ``mask`` (B, T) bool True = real step (None to
    use every step).
    """

    @dataclass
    class _AcceptedKeys:
        action: NestedKey = "action"
        mask: NestedKey | None = "mask"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_bc", "nll_last", "action_mse"]

    def __init__(self, actor_network: ProbabilisticTensorDictSequential) -> None:
        super().__init__()
        self.actor_network = actor_network
        self.loss_mask_key = None  # masking is explicit below

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = list(self.actor_network.in_keys) + [self.tensor_keys.action]
        return keys + ([self.tensor_keys.mask] if self.tensor_keys.mask is not None else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.tensor_keys.action)
        td = tensordict.copy()
        dist = self.actor_network.get_dist(td)
        nll = -dist.log_prob(action)  # (B, T)
        mask = None if self.tensor_keys.mask is None else tensordict.get(self.tensor_keys.mask, None)
        if mask is None:
            mask = torch.ones_like(nll, dtype=torch.bool)
        if mask.shape != nll.shape:
            raise ValueError(f"mask must have the loss shape {tuple(nll.shape)}, got {tuple(mask.shape)}")
        n_real = mask.sum().clamp_min(1)
        loss = torch.where(mask, nll, torch.zeros_like(nll)).sum() / n_real
        with torch.no_grad():
            det = dist.deterministic_sample
            mse = (((det - action) ** 2).mean(-1) * mask).sum() / n_real
        return TensorDict(
            {"loss_bc": loss, "nll_last": nll[..., -1].detach().mean(), "action_mse": mse}, batch_size=[]
        )
