"""The paper's baselines as agents: robomimic's BC and BC-RNN.

::

    from viola_rl import BC, BCRNN
    model = BCRNN("sorting", dataset="data/sorting.hdf5", preset="cpu")
    model.learn()

Both are :class:`~viola_rl.agents.imitation.ImitationAgent` with the policy family fixed by their config class
(:class:`~viola_rl.modules.BCConfig`, :class:`~viola_rl.modules.BCRNNConfig`); the networks and their configs
are in :mod:`viola_rl.modules.policies`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from viola_rl.agents.acting import PolicyState, step_frame, step_rnn
from viola_rl.agents.imitation import ImitationAgent
from viola_rl.modules import (
    BCConfig,
    BCRNNConfig,
    BCRNNNet,
    ImageProprioNet,
    find_module,
    make_bc_actor,
    make_bc_rnn_actor,
)

__all__ = ["BC", "BCRNN"]


class BC(ImitationAgent):
    """BC (robomimic): ResNet-18 spatial-softmax features of both cameras and proprioception of the current
    step, an MLP and a 5-mode GMM head. Trained without random erasing, as the paper's baseline was."""

    config_class = BCConfig  # policy "bc"

    def build_policy(self, config: BCConfig) -> torch.nn.Module:
        return make_bc_actor(config)

    def _bind_parts(self) -> None:
        super()._bind_parts()
        self.bc_net = find_module(self.policy, ImageProprioNet)

    def _embed(
        self, td: TensorDict, st: PolicyState, starts: torch.Tensor
    ) -> tuple[torch.Tensor, PolicyState]:
        return step_frame(self.bc_net, td)  # the current frame only


class BCRNN(ImitationAgent):
    """BC-RNN (robomimic): BC's per-step features through an LSTM; it trains on windows as long as the
    chunks it acts in (``rnn_horizon``), with its hidden state reset at each chunk."""

    config_class = BCRNNConfig  # policy "bc_rnn"

    def build_policy(self, config: BCRNNConfig) -> torch.nn.Module:
        return make_bc_rnn_actor(config)

    def _bind_parts(self) -> None:
        super()._bind_parts()
        self.rnn = find_module(self.policy, BCRNNNet)

    @property
    def window_length(self) -> int:
        """Training windows as long as the chunks it acts in (``rnn_horizon``, robomimic's seq_length)."""
        return int(self.policy_config.rnn_horizon)

    def _embed(
        self, td: TensorDict, st: PolicyState, starts: torch.Tensor
    ) -> tuple[torch.Tensor, PolicyState]:
        return step_rnn(self.rnn, self.policy_config.rnn_horizon, td, st, starts)
