"""Policy configuration and builders: VIOLA, VIOLA-Patch, BC and BC-RNN, all as GMM ``ProbabilisticActor``s.

Every actor reads the same (B, T) training batch (see docs/architecture.md) and writes per-step GMM parameters
``loc`` (B, T, M, A), ``scale`` (B, T, M, A), ``logits`` (B, T, M) and an ``action`` (B, T, A), so one loss
(:class:`viola_rl.objectives.ViolaBCLoss`) serves all of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor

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


@dataclass
class PolicyConfig:
    """Sizes and switches of every policy here; defaults are the paper's (MODEL.md)."""

    image_size: int = 128
    """Square image size in pixels; the VIOLA feature map is image_size / 8."""
    action_dim: int = 7
    joint_dim: int = 7
    gripper_dim: int = 2
    num_proposals: int = 20
    """K region proposals per step."""
    embed_dim: int = 64
    num_layers: int = 4
    num_heads: int = 6
    head_dim: int = 64
    ff_dim: int = 256
    dropout: float = 0.1
    drop_path: float = 0.1
    history: int = 10
    """Steps per window (H + 1)."""
    global_keypoints: int = 32
    eye_keypoints: int = 16
    roi_size: int = 6
    box_noise: float = 1.0
    """Uniform +-pixels of box noise in training mode."""
    action_token_init: Literal["normal", "zeros"] = "normal"
    mlp_dims: tuple[int, ...] = (1024, 1024)
    num_modes: int = 5
    min_std: float = 1e-4
    roi_impl: Literal["grid_sample", "torchvision"] = "grid_sample"
    channels_last: bool = True
    cnn_autocast: bool | None = None
    """Precision of the CNN trunks. None (default): decided at run time from the hardware of the device the
    trunks run on (:func:`viola_rl.hardware.autocast_dtype`: bf16 on CPUs with AMX / AVX-512-bf16 and on
    CUDA, fp32 on other CPUs, where bf16 is emulated and slower). True: always bf16 autocast; False: fp32."""
    # ablation switches (MODEL.md ladder); all True = VIOLA
    temporal_window: bool = True
    """False: each step attends to its own tokens only (transformer on the current step)."""
    temporal_code: bool = True
    region_visual: bool = True
    region_position: bool = True
    random_erasing: bool = True
    """Recorded only: the trainer applies random erasing."""
    proprio_norm: bool = False
    """Standardise joint/gripper positions with the training demos' statistics (:class:`ProprioNorm`);
    the paper did not normalise observations."""
    # VIOLA-Patch
    patch_grid: int = 4
    # BC / BC-RNN (robomimic)
    bc_trunk_depth: Literal["layer2", "layer4"] = "layer4"
    bc_keypoints: int = 32
    bc_feature_dim: int = 64
    rnn_hidden: int = 1000
    rnn_layers: int = 2
    rnn_horizon: int = 10

    def __post_init__(self) -> None:
        positive = (
            "image_size action_dim joint_dim gripper_dim num_proposals embed_dim num_layers num_heads head_dim "
            "ff_dim history global_keypoints eye_keypoints roi_size num_modes patch_grid bc_keypoints "
            "bc_feature_dim rnn_hidden rnn_layers rnn_horizon"
        ).split()
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"PolicyConfig.{name} must be a positive int, got {value!r}")
        if self.image_size % 8 != 0:
            raise ValueError(f"PolicyConfig.image_size must be divisible by 8, got {self.image_size!r}")
        if self.embed_dim % 8 != 0:
            raise ValueError(
                f"PolicyConfig.embed_dim must be divisible by 8 (box code), got {self.embed_dim!r}"
            )
        for name in ("dropout", "drop_path"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"PolicyConfig.{name} must be in [0, 1), got {getattr(self, name)!r}")
        if self.box_noise < 0 or self.min_std <= 0:
            raise ValueError(f"need box_noise >= 0 and min_std > 0, got {self.box_noise!r}, {self.min_std!r}")
        choices = {
            "action_token_init": ("normal", "zeros"),
            "roi_impl": ("grid_sample", "torchvision"),
            "bc_trunk_depth": ("layer2", "layer4"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"PolicyConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.cnn_autocast is not None and not isinstance(self.cnn_autocast, bool):
            raise ValueError(
                f"PolicyConfig.cnn_autocast must be True, False or None (hardware), got {self.cnn_autocast!r}"
            )
        self.mlp_dims = tuple(self.mlp_dims)
        if any((not isinstance(h, int)) or h <= 0 for h in self.mlp_dims):
            raise ValueError(f"PolicyConfig.mlp_dims must be positive ints, got {self.mlp_dims!r}")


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


def make_viola_actor(
    config: PolicyConfig, proposal_module: TensorDictModuleBase | None = None
) -> ProbabilisticActor:
    """VIOLA: :class:`ObjectCentricEncoder` -> MLP(1024, 1024) -> 5-mode GMM. Samples by default (as the
    authors did); use ``set_interaction_type("deterministic")`` for the most probable mode's mean."""
    return _gmm_actor(
        ObjectCentricEncoder(config, proposal_module), config.embed_dim, config, config.mlp_dims
    )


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
