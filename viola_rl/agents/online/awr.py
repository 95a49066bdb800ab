"""AWR: advantage-weighted BC of the GMM head (Peng et al. 2019) on demos and every online episode.

Each update refits the BC policy's own GMM head (the same module object as the BC agent's) with each step
weighted by ``exp(A / (awr_beta * std A))``, clipped at ``awr_max_weight``; ``A`` is the return that followed
the step (``awr_target="mc"``) or the n-step TD target (``"td"``) minus a learned state value ``V(s)``. It
acts like the BC policy, so it needs no RL actor, no Q critics and no selector, and builds none. The loss is
:class:`~viola_rl.objectives.awr.AWRLoss`; it reads stored embeddings (``finetune_encoder=False``).
"""

from __future__ import annotations

import torch
from torchrl.objectives import SoftUpdate

from viola_rl.agents.online.base import OnlineFinetuner
from viola_rl.agents.online.common import _head_actor
from viola_rl.modules.actor_critic import make_value_net
from viola_rl.objectives.awr import AWRLoss

__all__ = ["AWRFinetuner"]


class AWRFinetuner(OnlineFinetuner):
    """``OnlineFinetuner(..., method="awr")``: the GMM head and a state-value critic (with its Polyak target)."""

    METHOD = "awr"

    def _build(self) -> None:
        cfg, pc = self.config, self.policy_config
        self.awr_loss = AWRLoss(
            _head_actor(self.bc_head, pc.action_dim, None), make_value_net(pc.embed_dim, cfg.hidden),
            gamma=cfg.gamma, beta=cfg.awr_beta, max_weight=cfg.awr_max_weight, target=cfg.awr_target,
        )  # fmt: skip
        self.awr_updater = SoftUpdate(self.awr_loss, tau=cfg.tau)
        self.optimizers["bc"] = torch.optim.Adam(self.bc_head.parameters(), lr=cfg.lr)
        self.optimizers["value"] = torch.optim.Adam(
            self.awr_loss.value_network_params.values(True, True), lr=cfg.lr
        )

    def _warm_start_steps(self) -> bool:
        return self.config.critic_pretrain_steps > 0  # the actor's warm start is IBRL's: nothing to fit here

    def _warm_start(self) -> dict[str, float]:
        """Value-only steps on the demos, so the first weights read fitted values."""
        out = self._critic_steps_on_demos("value", self.awr_loss, "loss_value", self.awr_updater)
        metrics = {"critic_steps": float(self.config.critic_pretrain_steps)}
        if out is not None:
            metrics["value_loss"] = float(out["loss_value"].detach())
        return metrics

    def _losses(self) -> tuple[torch.Tensor, dict[str, float]]:
        out = self.awr_loss(self.replay.sample())  # demos + every online episode, weighted by advantage
        return out["loss_value"] + out["loss_actor"], {
            k: float(out[k].detach()) for k in self.awr_loss.out_keys
        }

    def _after_step(self) -> None:
        self.awr_updater.step()

    def _network_state(self) -> dict:
        return {"awr_loss": self.awr_loss.state_dict()}

    def _load_network_state(self, networks: dict) -> None:
        self.awr_loss.load_state_dict(networks["awr_loss"])

    def _network_weights(self) -> dict[str, torch.Tensor]:
        return {f"awr.{k}": v for k, v in self.awr_loss.state_dict().items()}
