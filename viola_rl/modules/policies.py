"""Policy builders (their configuration is :class:`viola_rl.modules.config.PolicyConfig`): VIOLA, VIOLA-Patch, BC and BC-RNN, all as GMM ``ProbabilisticActor``s.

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
from viola_rl.modules.encoder import (
    EMBEDDING_KEY,
    OBS_KEYS,
    ImageProprioNet,
    ObjectCentricEncoder,
    grid_boxes,
)
from viola_rl.modules.gmm import GMM, GMMHead

__all__ = [
    "PolicyConfig",
    "make_viola_actor",
    "make_patch_actor",
    "make_bc_actor",
    "make_bc_rnn_actor",
    "BCRNNNet",
    "BCRNNStepper",
    "find_module",
]


def _gmm_actor(
    body: TensorDictModuleBase, in_dim: int, config: PolicyConfig, hidden: tuple[int, ...]
) -> ProbabilisticActor:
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


def make_viola_actor(config: PolicyConfig) -> ProbabilisticActor:
    """VIOLA: :class:`ObjectCentricEncoder` -> MLP(1024, 1024) -> 5-mode GMM. Samples by default (as the
    authors did); use ``set_interaction_type("deterministic")`` for the most probable mode's mean. Reads
    ``proposals`` from its input (a :class:`~viola_rl.proposals.transform.ProposalTransform` on the env)."""
    return _gmm_actor(ObjectCentricEncoder(config), config.embed_dim, config, config.mlp_dims)


def make_patch_actor(config: PolicyConfig) -> ProbabilisticActor:
    """VIOLA-Patch: the same model over a fixed ``patch_grid x patch_grid`` grid of image patches (ignores
    ``proposals``)."""
    boxes = grid_boxes(config.image_size, config.patch_grid)
    return _gmm_actor(
        ObjectCentricEncoder(config, fixed_boxes=boxes), config.embed_dim, config, config.mlp_dims
    )


class _ObsModule(TensorDictModuleBase):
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


def make_bc_actor(config: PolicyConfig) -> ProbabilisticActor:
    """BC (robomimic): per step, two ResNet18Conv + SpatialSoftmax(32) + Linear(64) and proprio -> MLP ->
    GMM. Each step of the (B, T) batch is predicted from its own frame only."""
    net = ImageProprioNet(config)
    return _gmm_actor(_ObsModule(net, pass_mask=False), net.out_dim, config, config.mlp_dims)


class BCRNNNet(nn.Module):
    """BC-RNN body: :class:`ImageProprioNet` per step -> LSTM (``rnn_layers`` x ``rnn_hidden``) over the window.

    ``forward(agentview, eye, joint, gripper, mask=None)`` -> (B, T, hidden). With ``mask`` the state is held
    at zero through the padded steps at the start, so the first real step starts from the initial state.
    ``step(agentview, eye, joint, gripper, state)`` -> ((B, hidden), state) for closed-loop use.
    """

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.obs = ImageProprioNet(config)
        self.lstm = nn.LSTM(self.obs.out_dim, config.rnn_hidden, config.rnn_layers, batch_first=True)

    def forward(
        self,
        agentview: torch.Tensor,
        eye: torch.Tensor,
        joint: torch.Tensor,
        gripper: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        feats = self.obs(agentview, eye, joint, gripper)
        if mask is None:
            return self.lstm(feats)[0]
        outs, state = [], None
        for t in range(feats.shape[1]):
            out, (h, c) = self.lstm(feats[:, t : t + 1], state)
            keep = mask[:, t].to(h.dtype)[None, :, None]
            state = (h * keep, c * keep)
            outs.append(out)
        return torch.cat(outs, dim=1)

    def step(
        self,
        agentview: torch.Tensor,
        eye: torch.Tensor,
        joint: torch.Tensor,
        gripper: torch.Tensor,
        state: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        feats = self.obs(agentview, eye, joint, gripper)  # (B, F)
        out, state = self.lstm(feats[:, None], state)
        return out[:, 0], state


def make_bc_rnn_actor(config: PolicyConfig) -> ProbabilisticActor:
    """BC-RNN (robomimic): :class:`BCRNNNet` -> GMM directly (no MLP after the LSTM)."""
    return _gmm_actor(_ObsModule(BCRNNNet(config), pass_mask=True), config.rnn_hidden, config, ())


def find_module(root: nn.Module, cls: type) -> nn.Module:
    """The first submodule of ``root`` that is an instance of ``cls`` (e.g. the encoder inside an actor)."""
    for m in root.modules():
        if isinstance(m, cls):
            return m
    raise LookupError(f"no {cls.__name__} inside {type(root).__name__}")


class BCRNNStepper:
    """Closed-loop BC-RNN: keeps the LSTM state and resets it every ``horizon`` steps (as robomimic does).

    ``stepper.reset()`` at episode start; ``stepper(obs_td, deterministic=False)`` with (B, ...) observation
    entries -> action (B, A).
    """

    def __init__(self, actor: ProbabilisticActor, horizon: int = 10) -> None:
        self.net = find_module(actor, BCRNNNet)
        self.head = find_module(actor, GMMHead)
        self.horizon = horizon
        self.reset()

    def reset(self) -> None:
        self.state: tuple[torch.Tensor, torch.Tensor] | None = None
        self.count = 0

    @torch.no_grad()
    def __call__(self, obs_td: TensorDictBase, deterministic: bool = False) -> torch.Tensor:
        if self.count % self.horizon == 0:
            self.state = None
        out, self.state = self.net.step(*[obs_td.get(k) for k in OBS_KEYS], state=self.state)
        self.count += 1
        dist = GMM(*self.head(out))
        return dist.deterministic_sample if deterministic else dist.sample()
