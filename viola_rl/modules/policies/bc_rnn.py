"""BC-RNN (robomimic): its configuration (:class:`BCRNNConfig`), its network (:func:`make_bc_rnn_actor`,
:class:`BCRNNNet`) and closed-loop stepping (:class:`BCRNNStepper`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import ProbabilisticActor

from viola_rl.modules.config import ImageProprioConfig, check_positive, register_policy_config
from viola_rl.modules.encoder import OBS_KEYS, ImageProprioNet
from viola_rl.modules.gmm import GMM, GMMHead
from viola_rl.modules.policies.common import ObsModule, find_module, gmm_actor

__all__ = ["BCRNNConfig", "BCRNNNet", "BCRNNStepper", "make_bc_rnn_actor"]


@register_policy_config("bc_rnn")
@dataclass
class BCRNNConfig(ImageProprioConfig):
    """BC-RNN's settings: robomimic's observation net (:class:`ImageProprioConfig`) and the LSTM over it. No
    MLP after the LSTM (robomimic's GMM reads the LSTM's output directly)."""

    rnn_hidden: int = 1000
    rnn_layers: int = 2
    rnn_horizon: int | None = None
    """Steps per chunk: it trains on windows this long and resets its state every ``rnn_horizon`` steps when
    acting (robomimic's seq_length = rnn.horizon). None: ``history`` (one number, the window length T)."""

    def __post_init__(self) -> None:
        if self.rnn_horizon is None:
            self.rnn_horizon = self.history
        super().__post_init__()
        check_positive(self, ("rnn_hidden", "rnn_layers", "rnn_horizon"))


class BCRNNNet(nn.Module):
    """BC-RNN body: :class:`ImageProprioNet` per step -> LSTM (``rnn_layers`` x ``rnn_hidden``) over the window.

    ``forward(agentview, eye, joint, gripper, mask=None)`` -> (B, T, hidden). With ``mask`` the state is held
    at zero through the padded steps at the start, so the first real step starts from the initial state.
    ``step(agentview, eye, joint, gripper, state)`` -> ((B, hidden), state) for closed-loop use.
    """

    def __init__(self, config: BCRNNConfig) -> None:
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


def make_bc_rnn_actor(config: BCRNNConfig) -> ProbabilisticActor:
    """BC-RNN (robomimic): :class:`BCRNNNet` -> GMM directly (no MLP after the LSTM)."""
    return gmm_actor(ObsModule(BCRNNNet(config), pass_mask=True), config.rnn_hidden, config, ())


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
