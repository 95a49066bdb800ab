"""Filtered BC: behavioural cloning of the GMM head on the demos and the successful online episodes.

The baseline the critic-driven methods must beat at the same acting budget and update-to-data ratio: each
update is one GMM negative log-likelihood step on a batch mixing demos with successful episodes
(``offline_fraction``). It acts like the BC policy and builds no network of its own.
"""

from __future__ import annotations

import torch

from viola_rl.agents.online.base import OnlineFinetuner
from viola_rl.agents.online.common import _head_actor
from viola_rl.objectives.bc import ViolaBCLoss

__all__ = ["FilteredBCFinetuner"]


class FilteredBCFinetuner(OnlineFinetuner):
    """``OnlineFinetuner(..., method="filtered_bc")``: one optimiser, on the GMM head (and the encoder's
    transformer with ``finetune_encoder``)."""

    METHOD = "filtered_bc"

    def _build(self) -> None:
        self.bc_loss = ViolaBCLoss(_head_actor(self.bc_head, self.policy_config.action_dim, self.feature))
        self.bc_loss.set_keys(mask=None)
        self.optimizers["bc"] = torch.optim.Adam(self.bc_head.parameters(), lr=self.config.lr)

    def _losses(self) -> tuple[torch.Tensor, dict[str, float]]:
        total = self.bc_loss(self.success_replay.sample())["loss_bc"]
        return total, {"loss_bc": float(total.detach())}
