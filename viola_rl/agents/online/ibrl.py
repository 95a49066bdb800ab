"""IBRL: RL on top of the frozen BC policy (Hu et al. 2023), with the options past it that
``docs/architecture.md`` ("Online fine-tuning") explains.

The RL actor and twin critics read the BC policy's own encoder (the same module object): with the default
frozen encoder every step's embedding is computed once, while acting or when the demos are loaded, and the
replay buffer stores embeddings, so an update is a few small MLPs. ``finetune_encoder=True`` stores each
transition's window of per-frame tokens instead and trains the encoder's temporal transformer with the critic
loss (its own learning rate); the CNN trunks stay frozen (their outputs are what is cached).

Acting and the TD target take the critic's choice between the BC proposal (a GMM draw, or its mode) and the RL
actor's (``bootstrap``). Without an RL actor (``rl_proposal=False``, ``il_samples=N``) the critic picks the best
of N draws of the BC policy (EMaQ's operator); ``self_imitation=True`` adds filtered BC's step on the GMM head
to every update. With ``steer_shift`` the RL actor steers the BC head's own mixture
(:class:`~viola_rl.modules.actor_critic.SteeredGMMActorNet`) instead of proposing an action of its own.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from viola_rl.agents.online.base import OnlineFinetuner
from viola_rl.agents.online.common import _head_actor
from viola_rl.hardware import autocast_dtype
from viola_rl.modules.actor_critic import (
    IBRLPolicy,
    IBRLSelector,
    make_bc_proposal,
    make_critic,
    make_rl_actor,
)
from viola_rl.modules.encoder import EMBEDDING_KEY
from viola_rl.objectives.bc import ViolaBCLoss
from viola_rl.objectives.ibrl import IBRLLoss

__all__ = ["IBRLFinetuner"]


class IBRLFinetuner(OnlineFinetuner):
    """``OnlineFinetuner(..., method="ibrl")``: the RL actor, twin critics and their targets (one
    :class:`~viola_rl.objectives.ibrl.IBRLLoss`), and the acting selector that scores proposals with the
    target critic."""

    METHOD = "ibrl"

    def _build(self) -> None:
        cfg, pc = self.config, self.policy_config
        # this order of construction draws the initial weights from cfg.seed as earlier versions did
        self.bc_proposal = make_bc_proposal(self.bc.policy, sample=cfg.il_proposal == "sample")
        steer = None if cfg.steer_shift is None else self.bc_proposal.module.head
        self.actor = make_rl_actor(
            pc.embed_dim, pc.action_dim, cfg.hidden, cfg.actor_dropout, residual_scale=cfg.residual_scale,
            steer=steer, steer_shift=cfg.steer_shift or 1.0, steer_logit_shift=cfg.steer_logit_shift,
        )  # fmt: skip
        critic = make_critic(pc.embed_dim, pc.action_dim, cfg.hidden)
        # the mode is one proposal, however many draws are asked for
        self._il_samples = cfg.il_samples if cfg.il_proposal == "sample" else 1
        self.loss = IBRLLoss(
            self.actor, critic, self.bc_proposal, bounds=(-1.0, 1.0), policy_noise=cfg.sigma,
            noise_clip=cfg.noise_clip, bootstrap=cfg.bootstrap, soft_beta=cfg.soft_beta,
            feature_network=self.feature, cql_alpha=cfg.cql_alpha, cql_actions=cfg.cql_actions,
            il_samples=self._il_samples, rl_proposal=cfg.rl_proposal,
            cql_autocast=autocast_dtype(self.bc.device, cfg.cql_precision),
        )  # fmt: skip
        self.loss.make_value_estimator(gamma=cfg.gamma)
        self.target_updater = SoftUpdate(self.loss, tau=cfg.tau)
        beta = None if cfg.bootstrap == "ibrl" else cfg.soft_beta
        self.selector = IBRLSelector(
            [critic.module.__class__(pc.embed_dim, pc.action_dim, cfg.hidden) for _ in range(2)], beta
        )
        self._sync_selector()
        #: self-imitation's filtered-BC step on the GMM head (None without ``self_imitation``)
        self.bc_loss: ViolaBCLoss | None = None
        if cfg.self_imitation:
            self.bc_loss = ViolaBCLoss(_head_actor(self.bc_head, pc.action_dim, self.feature))
            self.bc_loss.set_keys(mask=None)
        if cfg.rl_proposal:
            self.optimizers["actor"] = torch.optim.Adam(
                self.loss.actor_network_params.values(True, True), lr=cfg.lr
            )
        self.optimizers["critic"] = torch.optim.Adam(
            self.loss.qvalue_network_params.values(True, True), lr=cfg.lr
        )
        if cfg.self_imitation:
            self.optimizers["bc"] = torch.optim.Adam(self.bc_head.parameters(), lr=cfg.lr)

    def _sync_selector(self) -> None:
        """Copy the TARGET critic's weights into the acting selector (IBRL scores proposals with it)."""
        target = self.loss.target_qvalue_network_params
        for i, head in enumerate(self.selector.critics):
            TensorDict.from_module(head).data.update_(target[i]["module"].data)

    def make_policy(self, explore: bool = True) -> IBRLPolicy:
        """The acting policy (shares every module with this agent): the critic's pick between the BC proposal
        and the RL actor's (``bootstrap="td3"``: the RL actor alone), with exploration noise while ``explore``."""
        mode = "rl" if self.config.bootstrap == "td3" else "ibrl"
        return IBRLPolicy(
            self.encoder, self.bc_head, self.actor.module, self.selector, history=self.history,
            sigma=self.config.sigma, mode=mode, explore=explore,
            il_sample=self.config.il_proposal == "sample", il_samples=self._il_samples,
            rl_proposal=self.config.rl_proposal or mode != "ibrl", rl_sample=True,
        )  # fmt: skip

    def _set_predict_mode(self, policy: IBRLPolicy, deterministic: bool) -> None:
        policy.explore = False  # the RL actor's mean; the BC proposal is a GMM sample unless deterministic
        policy.il_sample = self.config.il_proposal == "sample" and not deterministic
        policy.rl_sample = not deterministic  # a steering actor draws from its mixture, as the BC policy does

    def _eval_mode(self, on: bool) -> None:
        self.actor.train(not on)  # dropout only in updates: IBRL acts with the actor in eval mode

    # -------------------------------------------------------------- updates
    def _warm_start_steps(self) -> bool:
        return bool(self.config.actor_pretrain_steps or self.config.critic_pretrain_steps)

    def _warm_start(self) -> dict[str, float]:
        """``actor_pretrain_steps`` MSE steps of the RL actor on the demos, then ``critic_pretrain_steps``
        critic-only TD steps on demo batches. The target actor is set to the fitted actor; the critic's target
        follows by Polyak as in training."""
        cfg, metrics = self.config, {}
        opt = self.optimizers.get("actor")
        self.actor.train()
        for _ in range(cfg.actor_pretrain_steps):
            loss = self._actor_demo_sq_error().sum(-1).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            metrics["actor_mse"] = float(loss.detach())
        metrics["actor_steps"] = float(cfg.actor_pretrain_steps)
        if cfg.actor_pretrain_steps:
            # the target actor starts as the fitted actor (Polyak would take ~1/tau steps)
            with torch.no_grad():
                self.loss.target_actor_network_params.update_(self.loss.actor_network_params.detach())
        out = self._critic_steps_on_demos("critic", self.loss, "loss_qvalue", self.target_updater)
        if out is not None:
            metrics["critic_loss"] = float(out["loss_qvalue"].detach())
            metrics["bc_chosen_frac"] = float(out["bc_chosen_frac"].detach().mean())
        metrics["critic_steps"] = float(cfg.critic_pretrain_steps)
        self._sync_selector()
        return metrics

    def _losses(self) -> tuple[torch.Tensor, dict[str, float]]:
        """Critic + actor (IBRL, or TD3+BC with ``actor_bc_alpha``), plus self-imitation's BC step."""
        cfg = self.config
        out = self.loss(self.replay.sample())
        keys = ("loss_qvalue", "loss_actor", "bc_chosen_frac") + (
            ("cql_penalty",) if cfg.cql_alpha > 0 else ()
        )
        metrics = {k: float(out[k].detach().mean()) for k in keys}
        total = out["loss_qvalue"]
        if cfg.rl_proposal:
            actor_loss = out["loss_actor"]
            if cfg.actor_bc_alpha is not None:
                actor_loss, metrics["actor_bc_mse"] = self._td3_bc_actor_loss(actor_loss)
            total = total + actor_loss
        if self.bc_loss is not None:  # the filtered-BC step on the GMM head, same batch as the baseline
            loss_bc = self.bc_loss(self.success_replay.sample())["loss_bc"]
            metrics["loss_bc"] = float(loss_bc.detach())
            total = total + loss_bc
        return total, metrics

    def _after_step(self) -> None:
        self.target_updater.step()
        self._sync_selector()

    def _actor_demo_sq_error(self) -> torch.Tensor:
        """(batch_size, A) squared error of the RL actor on a fresh demo batch (stored embeddings: the
        configuration refuses this with ``finetune_encoder``)."""
        demo = self.demo_buffer.sample()
        emb = demo.get(EMBEDDING_KEY)
        if self.loss.residual:  # the corrected draw of the BC policy (drawn the way the loss draws it)
            base = self.loss._with_bc_action(demo.select(EMBEDDING_KEY)).get(self.loss.tensor_keys.bc_action)
            pred = self.actor.module(emb, base)
        else:
            pred = self.actor.module(emb)
        return (pred - demo.get("action").clamp(-1, 1)).pow(2)

    def _td3_bc_actor_loss(self, loss_actor: torch.Tensor) -> tuple[torch.Tensor, float]:
        """TD3+BC: ``alpha * loss_actor / mean|Q|`` + the actor's MSE to the actions of a demo batch.

        ``loss_actor`` is -mean(min Q) over the batch, so its magnitude is mean|Q| when the Q values share a
        sign (they do with a sparse reward in [0, 1])."""
        bc = self._actor_demo_sq_error().mean()
        q_scale = loss_actor.detach().abs().clamp_min(1e-6)
        return self.config.actor_bc_alpha * loss_actor / q_scale + bc, float(bc.detach())

    # -------------------------------------------------------------- persistence
    def _network_state(self) -> dict:
        return {"loss": self.loss.state_dict()}

    def _load_network_state(self, networks: dict) -> None:
        self.loss.load_state_dict(networks["loss"])
        self._sync_selector()

    def _network_weights(self) -> dict[str, torch.Tensor]:
        return {f"online.{k}": v for k, v in self.loss.state_dict().items()}
