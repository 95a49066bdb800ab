"""Online fine-tuning of a trained VIOLA policy: IBRL (RL on top of the frozen BC policy) and filtered BC.

::

    bc = VIOLA.load("outputs/bc_sorting/cpu/model.pt")
    ft = OnlineFinetuner(bc, "sorting", dataset="outputs/bc_sorting/cpu/sorting_64px_30demos.hdf5", method="ibrl")
    ft.learn(total_frames=20_000)
    ft.save("runs/ft")                        # weights, optimisers, counters AND the replay buffers
    ft = OnlineFinetuner.load("runs/ft")      # ... and ft.learn(...) continues

The RL actor and twin critics read the BC policy's own encoder (the same module object): with the default
frozen encoder every step's embedding is computed once, while acting or when the demos are loaded, and the
replay buffer stores embeddings, so an update is a few small MLPs. ``finetune_encoder=True`` stores each
transition's window of per-frame tokens instead and trains the encoder's temporal transformer with the critic
loss (its own learning rate); the CNN trunks stay frozen (their outputs are what is cached).

Without an RL actor (``rl_proposal=False``, ``il_samples=N``) the critic picks the best of N draws of the BC
policy, for acting and in the TD target (EMaQ's operator); ``self_imitation=True`` adds filtered BC's step on
the GMM head to every update.

Data: TorchRL collectors (``Collector``, or ``MultiSyncCollector`` with ``num_workers > 1``) over
``viola_rl.envs.make_env`` + ``InitTracker``; complete episodes are turned into n-step transitions (own code,
see :func:`episode_transitions`) and written to an ``OfflineToOnlineReplayBuffer`` whose offline part holds
the demonstrations. The filtered-BC baseline clones demos + successful online episodes with the same
acting budget and update-to-data ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import LazyTensorStorage, OfflineToOnlineReplayBuffer, ReplayBuffer
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import SoftUpdate

from viola_rl.agents.trainer import atomic_save, get_rng_state, set_rng_state
from viola_rl.modules.encoder import EMBEDDING_KEY, ObjectCentricEncoder
from viola_rl.modules.gmm import GMM, GMMHead
from viola_rl.modules.online import (
    FRAME_TOKENS_KEY,
    IBRLPolicy,
    IBRLSelector,
    make_bc_proposal,
    make_critic,
    make_rl_actor,
    make_value_net,
)
from viola_rl.objectives.awr import AWRLoss
from viola_rl.objectives.bc import ViolaBCLoss
from viola_rl.objectives.ibrl import IBRLLoss

__all__ = ["OnlineConfig", "OnlineFinetuner", "episode_transitions", "finetune_main", "make_collector_env"]

log = logging.getLogger(__name__)
FORMAT = "viola_rl.online/1"
WINDOW_KEY, WINDOW_MASK_KEY = ("viola", "window"), ("viola", "window_mask")


@dataclass
class OnlineConfig:
    """Settings of online fine-tuning; the defaults are IBRL's published ones (see /work/shared/ONLINE.md)."""

    method: Literal["ibrl", "filtered_bc", "awr"] = "ibrl"
    """``"ibrl"``: the critic's choice between BC and RL proposals (see ``rl_proposal``, ``il_samples``);
    ``"filtered_bc"``: BC on demos + successful episodes; ``"awr"``: advantage-weighted BC of the GMM head on
    demos + every online episode, with a state-value critic (:class:`~viola_rl.objectives.awr.AWRLoss`).
    The default stays IBRL's, but on Sorting at 8000 env steps only ``awr`` (64 -> 84 %) and ``filtered_bc``
    (-> 80 %) improved the cpu-preset policy; every IBRL variant lost it (``results/online_finetune_sorting.md``,
    ``docs/architecture.md``)."""
    variant: str = "canonical"
    horizon: int | None = None
    """Episode length while collecting (None: the task's evaluation horizon)."""
    num_workers: int = 2
    """Collector processes (1: in-process ``Collector``)."""
    frames_per_batch: int = 100
    """Env steps per collector batch (over all workers); updates run after each batch."""
    utd: float = 0.5
    """Gradient updates per env step (IBRL pixel: 0.5)."""
    learning_starts: int = 0
    """Env steps before the first update (the demos are in the buffer from the start)."""
    actor_pretrain_steps: int = 0
    """IBRL warm start, before any env step: gradient steps that fit the RL actor to the demo actions (MSE on
    the stored embeddings, batch ``batch_size``), so a_RL starts near the BC policy instead of at random (as in
    IBRL's RFT baseline). 0 = IBRL as published: a fresh actor, which the untrained critic then prefers to the
    BC proposal on most states (Sorting: a_IL won 11-17 % of the TD-target picks in the first 400 updates)."""
    critic_pretrain_steps: int = 0
    """IBRL warm start, after the actor's: critic-only TD updates (IBRL targets) on demo batches, so the
    selector's first scores come from a critic that has seen the demos' returns."""
    actor_bc_alpha: float | None = None
    """None: IBRL's actor loss, -min Q. A number: TD3+BC's regularised actor loss (Fujimoto & Gu 2021),
    ``-alpha * Q / mean|Q| + MSE(actor(s_demo), a_demo)`` (|Q| from this batch, detached; the MSE on a separate
    demo batch of ``batch_size``, averaged over action dims; TD3+BC uses alpha = 2.5). Without it, on Sorting
    the actor left the demos within 4000 updates (MSE 0.6-1.9 per dim, gripper sign at chance) while the
    critic still scored its actions above the BC proposal's, and IBRL then failed every episode."""
    batch_size: int = 256
    n_step: int = 3
    gamma: float = 0.99
    tau: float = 0.01
    sigma: float = 0.1
    """Exploration std on the RL proposal, and the target/actor smoothing std."""
    noise_clip: float = 0.3
    actor_dropout: float = 0.5
    hidden: tuple[int, ...] = (1024, 1024)
    lr: float = 1e-4
    """Adam learning rate of the actor, the critics and (filtered BC) the BC head."""
    finetune_encoder: bool = False
    encoder_lr: float = 1e-4
    bootstrap: Literal["ibrl", "ibrl_soft", "td3"] = "ibrl"
    """How the acting policy and the TD target pick the action: IBRL's greedy choice by the critic between the
    BC proposal and the RL actor's (``"ibrl"``), soft IBRL's softmax(soft_beta * Q) draw (``"ibrl_soft"``), or
    the RL actor alone (``"td3"``; with ``residual_scale`` this is residual RL on top of the BC policy)."""
    residual_scale: float | None = None
    """None: the RL actor proposes an action of its own (IBRL). A number in (0, 2]: the RL actor is a residual
    correction of the BC proposal, ``a_IL + residual_scale * tanh(MLP([s, a_IL]))``, zero at the start (see
    :class:`~viola_rl.modules.online.ResidualActorNet`); it keeps the BC policy's sampling, which a
    deterministic actor loses."""
    il_proposal: Literal["sample", "mode"] = "sample"
    """IBRL's BC proposal, for acting and in the TD target: a draw from the BC policy's GMM (the way the BC
    policy acts, and is evaluated in the paper) or its most probable component's mean (IBRL's deterministic
    IL policy). ``sample`` by default: the cpu-preset Sorting policy solved 22 of 30 fixed Canonical scenes
    sampled and 7 of the same 30 with the mode (horizon 600, 2026-12-13)."""
    soft_beta: float = 10.0
    il_samples: int = 1
    """BC proposals per state, for acting and in the TD target (IBRL: 1). With N > 1 (and ``il_proposal=
    "sample"``) the critic picks the best of N draws of the BC policy's GMM, and of the RL proposal if
    ``rl_proposal``."""
    rl_proposal: bool = True
    """Whether the RL actor proposes (IBRL). False: no RL actor is trained or consulted; acting and the TD
    target take the critic's best of the ``il_samples`` BC draws, EMaQ's operator (Ghasemipour et al. 2021).
    Every action then is one the BC policy itself could take, which is what the RL actors here lacked: each
    variant's actor drifted to actions the critic over-scored (see ``actor_bc_alpha``, ``residual_scale``)."""
    self_imitation: bool = False
    """IBRL method: each update also takes the filtered-BC step on the BC policy's GMM head (demos plus the
    successful online episodes, the baseline's batch), so the proposals improve along with the critic. The
    gain over ``method="filtered_bc"`` at equal env steps is then what the critic's choice adds."""
    awr_beta: float = 1.0
    """AWR: temperature of the weights ``exp(A / (awr_beta * std(A)))`` (advantages over their batch spread).
    """
    awr_max_weight: float = 20.0
    """AWR: clip of those weights (AWR's 20)."""
    awr_target: Literal["mc", "td"] = "mc"
    """AWR: the advantage's return: the discounted return that followed the step (``"mc"``, stored with every
    transition; AWR's own choice is TD(lambda) close to it) or the n-step TD target (``"td"``)."""
    cql_alpha: float = 0.0
    """Weight of a conservative critic term (CQL-style: the soft maximum of Q over ``cql_actions`` uniform and as
    many RL-actor actions, minus Q of the stored action); 0 = IBRL as published. Aimed at what sank IBRL on
    Sorting: the critic scored actions the data never took (the actor's drift to the action bounds) above the
    demos' own."""
    cql_actions: int = 4
    cql_calibrated: bool = True
    """With ``cql_alpha``: Cal-QL's lower bound, the out-of-data values in that term are raised to at least the
    state's Monte-Carlo return (stored with every transition as ``mc_return``)."""
    offline_fraction: float = 0.5
    """Share of each batch drawn from the demonstrations."""
    online_capacity: int = 200_000
    num_demos: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in ("ibrl", "filtered_bc", "awr"):
            raise ValueError(f"method must be 'ibrl', 'filtered_bc' or 'awr', got {self.method!r}")
        if self.method == "awr" and self.finetune_encoder:
            raise ValueError("method='awr' reads stored embeddings: it needs finetune_encoder=False")
        if self.awr_target not in ("mc", "td"):
            raise ValueError(f"awr_target must be 'mc' or 'td', got {self.awr_target!r}")
        if not self.awr_beta > 0 or self.awr_max_weight < 1:
            raise ValueError(
                f"need awr_beta > 0 and awr_max_weight >= 1, got {self.awr_beta!r}, {self.awr_max_weight!r}"
            )
        if self.bootstrap not in ("ibrl", "ibrl_soft", "td3"):
            raise ValueError(f"bootstrap must be 'ibrl', 'ibrl_soft' or 'td3', got {self.bootstrap!r}")
        if self.residual_scale is not None and not 0 < self.residual_scale <= 2:
            raise ValueError(
                f"OnlineConfig.residual_scale must be in (0, 2] (actions lie in [-1, 1]) or None, "
                f"got {self.residual_scale!r}"
            )
        if self.il_proposal not in ("sample", "mode"):
            raise ValueError(f"il_proposal must be 'sample' or 'mode', got {self.il_proposal!r}")
        if self.cql_alpha < 0:
            raise ValueError(f"OnlineConfig.cql_alpha must be >= 0, got {self.cql_alpha!r}")
        if not self.rl_proposal and (
            self.bootstrap == "td3" or self.residual_scale is not None or self.actor_pretrain_steps
        ):
            raise ValueError(
                "OnlineConfig.rl_proposal=False (no RL actor) needs bootstrap 'ibrl' or 'ibrl_soft', no "
                f"residual_scale and actor_pretrain_steps=0; got bootstrap={self.bootstrap!r}, "
                f"residual_scale={self.residual_scale!r}, actor_pretrain_steps={self.actor_pretrain_steps!r}"
            )
        for name in (
            "num_workers",
            "frames_per_batch",
            "batch_size",
            "n_step",
            "online_capacity",
            "cql_actions",
            "il_samples",
        ):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"OnlineConfig.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("actor_pretrain_steps", "critic_pretrain_steps"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"OnlineConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.actor_bc_alpha is not None and not self.actor_bc_alpha > 0:
            raise ValueError(f"OnlineConfig.actor_bc_alpha must be > 0 or None, got {self.actor_bc_alpha!r}")
        if self.utd < 0 or not 0 < self.offline_fraction < 1 or not 0 < self.gamma <= 1:
            raise ValueError(
                f"need utd >= 0, 0 < offline_fraction < 1, 0 < gamma <= 1; got {self.utd}, "
                f"{self.offline_fraction}, {self.gamma}"
            )
        self.hidden = tuple(int(h) for h in self.hidden)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d


def make_collector_env(
    task: str,
    variant: str,
    image_size: int,
    horizon: int | None,
    seed: int,
    proprio_keys: Sequence[str],
    render_quality: str = "fast",
):
    """``make_env`` + ``InitTracker`` (writes ``is_init``, which resets the policy's token history), with the
    evaluation protocol's warm-up after every reset (5 zero-motion steps, gripper open: without it the cpu
    Sorting policy solved 0 of 3 scenes that it solved 2 of with it). Module-level so ``functools.partial``
    of it pickles into collector workers."""
    from torchrl.envs import InitTracker, TransformedEnv

    from viola_rl.envs import make_env
    from viola_rl.evaluation.rollout import WARMUP_STEPS

    kwargs = {} if horizon is None else {"horizon": horizon}
    env = make_env(task, variant, image_size=image_size, proprio_keys=proprio_keys, seed=seed,
                   warmup_steps=WARMUP_STEPS, render_quality=render_quality, **kwargs)  # fmt: skip
    return TransformedEnv(env, InitTracker())


# ------------------------------------------------------------------------------------------ transitions
def _windows(tokens: torch.Tensor, history: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(L, T, N, D) windows ending at each frame and their (L, T) masks (False before the first frame)."""
    idx = torch.arange(tokens.shape[0])[:, None] - (history - 1) + torch.arange(history)[None]
    mask = idx >= 0
    return tokens[idx.clamp_min(0)] * mask[..., None, None], mask


@torch.no_grad()
def _embed(encoder: ObjectCentricEncoder, windows: torch.Tensor, mask: torch.Tensor, chunk: int = 256):
    return torch.cat(
        [
            encoder.aggregate(windows[i : i + chunk], mask[i : i + chunk])
            for i in range(0, len(windows), chunk)
        ]
    )


def episode_transitions(
    tokens: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    terminated: bool,
    *,
    encoder: ObjectCentricEncoder,
    history: int,
    n_step: int = 3,
    gamma: float = 0.99,
    store: Literal["embedding", "tokens"] = "embedding",
    mc_return: bool = False,
) -> TensorDict:
    """n-step transitions (L,) of one complete episode.

    Args:
        tokens: (L + 1, N_tok, D) per-frame tokens of the L observations and the final next observation.
        actions: (L, A); rewards: (L,) (sparse 1 on success).
        terminated: the episode ended in success (no bootstrap past its end); else it was cut by the
            horizon and the last transitions bootstrap from the final next observation.

    Step t gets ``("next", "reward")`` = sum_{j<k} gamma^j r_{t+j} with k = min(n, L - t), the features of
    observation t + k under ``"next"``, ``steps_to_next_obs`` = k (the loss discounts by gamma^k) and
    ``("next", "terminated")`` = terminated and t + k == L. (Own code rather than ``MultiStepTransform``:
    the episode is complete here, and its features need the whole episode anyway.) With ``mc_return`` step t
    also gets ``mc_return`` = sum_{j>=t} gamma^(j-t) r_j, the discounted return that followed it (Cal-QL).
    """
    length = actions.shape[0]
    if tokens.shape[0] != length + 1 or rewards.reshape(-1).shape[0] != length:
        raise ValueError(
            f"need tokens (L+1, ...), actions (L, A), rewards (L,); got {tokens.shape[0]}, {length}"
        )
    t = torch.arange(length)
    k = (length - t).clamp_max(n_step)
    r = torch.cat([rewards.reshape(-1).float(), torch.zeros(n_step)])
    ret = sum(gamma**j * r[t + j] * (j < k) for j in range(n_step))
    nxt = t + k
    end = nxt == length
    windows, mask = _windows(tokens, history)
    if store == "embedding":
        emb = _embed(encoder, windows, mask)
        obs, next_obs = {EMBEDDING_KEY: emb[:length]}, {EMBEDDING_KEY: emb[nxt]}
    else:
        w = windows.to(torch.bfloat16)
        obs = {WINDOW_KEY: w[:length], WINDOW_MASK_KEY: mask[:length]}
        next_obs = {WINDOW_KEY: w[nxt], WINDOW_MASK_KEY: mask[nxt]}
    td = TensorDict({**obs, "action": actions.float(), "steps_to_next_obs": k[:, None]}, [length])
    if mc_return:
        disc = gamma ** torch.arange(length, dtype=torch.float64)
        togo = (rewards.reshape(-1).double() * disc).flip(0).cumsum(0).flip(0) / disc
        td.set("mc_return", togo.float()[:, None])
    td["next"] = TensorDict(
        {
            **next_obs,
            "reward": ret[:, None].float(),
            "done": end[:, None],
            "terminated": (end & bool(terminated))[:, None],
        },
        [length],
    )
    return td


class _WindowEmbedding(TensorDictModuleBase):
    """The encoder's temporal transformer over stored token windows -> ``("viola", "embedding")``."""

    def __init__(self, encoder: ObjectCentricEncoder) -> None:
        super().__init__()
        self.encoder = encoder
        self.in_keys, self.out_keys = [WINDOW_KEY, WINDOW_MASK_KEY], [EMBEDDING_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        window = tensordict.get(WINDOW_KEY).float()
        tensordict.set(EMBEDDING_KEY, self.encoder.aggregate(window, tensordict.get(WINDOW_MASK_KEY)))
        return tensordict


# ------------------------------------------------------------------------------------------ agent
class OnlineFinetuner:
    """IBRL fine-tuning (or the filtered-BC baseline) of a trained :class:`viola_rl.VIOLA` agent.

    Args:
        bc_agent: the trained VIOLA agent (``policy="viola"`` or ``"patch"``); its encoder is shared, not
            copied, and its GMM head is the IL proposal.
        task: the task to collect on (default: the agent's).
        dataset: robomimic HDF5 with the demonstrations (and ``obs/proposals``) for the offline buffer.
        config: an :class:`OnlineConfig`, or pass its fields as keyword arguments.
    """

    def __init__(
        self,
        bc_agent: Any,
        task: str | None = None,
        dataset: str | os.PathLike | None = None,
        config: OnlineConfig | None = None,
        **overrides: Any,
    ) -> None:
        self.config = dataclasses.replace(config or OnlineConfig(), **overrides)
        cfg = self.config
        self.bc = bc_agent
        self.task = task or bc_agent.task
        self.dataset = None if dataset is None else Path(dataset)
        if bc_agent.encoder is None:
            raise ValueError(
                "OnlineFinetuner needs a VIOLA/patch agent (it reads the object-centric encoder)"
            )
        self.encoder: ObjectCentricEncoder = bc_agent.encoder
        self.bc_head: GMMHead = bc_agent.head
        pc = bc_agent.policy_config
        self.history, self.store = pc.history, ("tokens" if cfg.finetune_encoder else "embedding")
        torch.manual_seed(cfg.seed)
        self.actor = make_rl_actor(
            pc.embed_dim, pc.action_dim, cfg.hidden, cfg.actor_dropout, residual_scale=cfg.residual_scale
        )
        critic = make_critic(pc.embed_dim, pc.action_dim, cfg.hidden)
        self.bc_proposal = make_bc_proposal(bc_agent.policy, sample=cfg.il_proposal == "sample")
        # the mode is one proposal, however many draws are asked for
        self._il_samples = cfg.il_samples if cfg.il_proposal == "sample" else 1
        feature = _WindowEmbedding(self.encoder) if cfg.finetune_encoder else None
        self.loss = IBRLLoss(
            self.actor, critic, self.bc_proposal, bounds=(-1.0, 1.0), policy_noise=cfg.sigma,
            noise_clip=cfg.noise_clip, bootstrap=cfg.bootstrap, soft_beta=cfg.soft_beta, feature_network=feature,
            cql_alpha=cfg.cql_alpha, cql_actions=cfg.cql_actions, il_samples=self._il_samples,
            rl_proposal=cfg.rl_proposal,
        )  # fmt: skip
        self.loss.make_value_estimator(gamma=cfg.gamma)
        self.target_updater = SoftUpdate(self.loss, tau=cfg.tau)
        beta = None if cfg.bootstrap == "ibrl" else cfg.soft_beta
        self.selector = IBRLSelector(
            [critic.module.__class__(pc.embed_dim, pc.action_dim, cfg.hidden) for _ in range(2)], beta
        )
        self._sync_selector()
        self.bc_loss = ViolaBCLoss(_head_actor(self.bc_head, pc.action_dim, feature))
        self.bc_loss.set_keys(mask=None)
        self.awr_loss: AWRLoss | None = None
        if cfg.method == "awr":
            self.awr_loss = AWRLoss(
                # the filtered-BC loss's actor (the shared head; no feature network: awr reads embeddings)
                self.bc_loss.actor_network, make_value_net(pc.embed_dim, cfg.hidden),
                gamma=cfg.gamma, beta=cfg.awr_beta, max_weight=cfg.awr_max_weight, target=cfg.awr_target,
            )  # fmt: skip
            self.awr_updater = SoftUpdate(self.awr_loss, tau=cfg.tau)
        self.optimizers = self._make_optimizers()
        self.encoder.requires_grad_(cfg.finetune_encoder)
        self.encoder.eval()
        self.frames, self.updates, self.episodes = 0, 0, 0
        self._update_debt = 0.0
        self.curve: dict[str, list[float]] = {"frames": [], "success": [], "episode_length": []}
        self._make_buffers()
        self._demos_loaded = False
        self.pretrain_metrics: dict[str, float] | None = None
        """Set by :meth:`warm_start` (None until it ran); saved in the checkpoint, so it runs once."""
        self._proposal_module = None
        self._eval_policy: IBRLPolicy | None = None

    @property
    def render_quality(self) -> str | None:
        """The render quality of the BC policy's demos: roll-outs and evaluations use envs of it."""
        return getattr(self.bc, "render_quality", None)

    @property
    def demos_loaded(self) -> bool:
        """Whether the demonstrations are in the offline buffer (``learn`` loads them first if not)."""
        return self._demos_loaded

    @property
    def policy_config(self) -> Any:
        """The BC agent's :class:`~viola_rl.modules.policies.PolicyConfig` (image size, history, ...)."""
        return self.bc.policy_config

    def weights(self) -> dict[str, torch.Tensor]:
        """Every weight that acting reads: the BC policy's (encoder and GMM head) and the IBRL actor and
        critics (current and target), under ``bc.`` and ``online.``; :func:`viola_rl.evaluation.parallel.
        model_record` hashes them to tell two fine-tuned models apart."""
        return {
            **{f"bc.{k}": v for k, v in self.bc.policy.state_dict().items()},
            **{f"online.{k}": v for k, v in self.loss.state_dict().items()},
            **(
                {}
                if self.awr_loss is None
                else {f"awr.{k}": v for k, v in self.awr_loss.state_dict().items()}
            ),
        }

    # -------------------------------------------------------------- construction
    def _make_optimizers(self) -> dict[str, torch.optim.Optimizer]:
        cfg = self.config
        opts: dict[str, torch.optim.Optimizer] = {}
        if cfg.method == "ibrl":
            if cfg.rl_proposal:
                opts["actor"] = torch.optim.Adam(self.loss.actor_network_params.values(True, True), lr=cfg.lr)
            opts["critic"] = torch.optim.Adam(self.loss.qvalue_network_params.values(True, True), lr=cfg.lr)
        if cfg.method in ("filtered_bc", "awr") or cfg.self_imitation:
            opts["bc"] = torch.optim.Adam(self.bc_head.parameters(), lr=cfg.lr)
        if cfg.method == "awr":
            opts["value"] = torch.optim.Adam(self.awr_loss.value_network_params.values(True, True), lr=cfg.lr)
        if cfg.finetune_encoder:
            params = (
                [*self.encoder.net.transformer.parameters(), *self.encoder.net.temporal.parameters()]
                if (self.encoder.net.temporal is not None)
                else list(self.encoder.net.transformer.parameters())
            )
            opts["encoder"] = torch.optim.Adam(params, lr=cfg.encoder_lr)
        return opts

    def _make_buffers(self, demo_capacity: int = 1) -> None:
        """The demo buffer (sized to the demos) and two mixes of it with online data: all episodes (IBRL)
        and successful episodes only (filtered BC)."""
        cfg = self.config
        self._demo_capacity = int(demo_capacity)
        self.demo_buffer = ReplayBuffer(
            storage=LazyTensorStorage(self._demo_capacity), batch_size=cfg.batch_size
        )
        self.replay, self.success_replay = (
            OfflineToOnlineReplayBuffer(
                self.demo_buffer,
                online_storage=LazyTensorStorage(cfg.online_capacity),
                offline_fraction=cfg.offline_fraction,
                batch_size=cfg.batch_size,
            )  # fmt: skip
            for _ in range(2)
        )

    def _sync_selector(self) -> None:
        """Copy the TARGET critic's weights into the acting selector (IBRL scores proposals with it)."""
        target = self.loss.target_qvalue_network_params
        for i, head in enumerate(self.selector.critics):
            TensorDict.from_module(head).data.update_(target[i]["module"].data)

    @property
    def proposal_module(self) -> nn.Module | None:
        if not self.encoder.uses_proposals:
            return None
        if self._proposal_module is None:
            # the BC agent's own (for 64 px frames: the RPN on upsampled frames, as for the training demos);
            # a bare RPN on the small frames proposes other boxes, and the policy then failed every episode
            self._proposal_module = self.bc.get_proposal_module()
        return self._proposal_module

    def make_policy(self, explore: bool = True) -> IBRLPolicy:
        """The acting policy (shares every module with this agent)."""
        mode = "bc" if self.config.method != "ibrl" else "rl" if self.config.bootstrap == "td3" else "ibrl"
        return IBRLPolicy(
            self.encoder, self.bc_head, self.actor.module, self.selector, history=self.history,
            sigma=self.config.sigma, mode=mode, explore=explore, proposal_module=self.proposal_module,
            il_sample=self.config.il_proposal == "sample", il_samples=self._il_samples,
            rl_proposal=self.config.rl_proposal or mode != "ibrl",
        )  # fmt: skip

    # -------------------------------------------------------------- data
    @torch.no_grad()
    def _frame_tokens(self, obs: TensorDictBase) -> torch.Tensor:
        if self.encoder.uses_proposals and "proposals" not in obs.keys():
            obs = obs.clone(False)
            obs.set("proposals", self.proposal_module(obs.select("agentview_image")).get("proposals"))
        return torch.cat([self.encoder.encode_frames(obs[i : i + 64]) for i in range(0, obs.shape[0], 64)])

    def load_demos(self, dataset: str | os.PathLike | None = None) -> int:
        """Encode the demonstrations once and fill the offline buffer; returns the transitions added."""
        from viola_rl.data.hdf5 import iter_demos

        path = Path(dataset) if dataset is not None else self.dataset
        if path is None:
            raise ValueError(
                "no demonstrations: OnlineFinetuner(..., dataset='demos.hdf5') or load_demos(path)"
            )
        k = self.bc.policy_config.num_proposals
        keys = ["agentview_image", "robot0_eye_in_hand_image", "robot0_joint_pos", "robot0_gripper_qpos"]
        keys += ["proposals"] if self.encoder.uses_proposals else []
        if len(self.replay.online_buffer) or len(self.success_replay.online_buffer):
            raise RuntimeError(
                "load_demos() must run before online data is collected (it rebuilds the buffers)"
            )
        parts = []
        for i, (_, demo) in enumerate(iter_demos(path, keys)):
            if self.config.num_demos is not None and i >= self.config.num_demos:
                break
            if "proposals" in demo.keys():
                demo.set("proposals", demo.get("proposals")[:, :k].contiguous())
            tokens = self._frame_tokens(demo)
            reward = torch.zeros(demo.shape[0])
            reward[-1] = 1.0  # demos end in success; sparse reward as online
            tokens = torch.cat([tokens, tokens[-1:]])  # the demo ends in success: its next obs is never used
            parts.append(self._transitions(tokens, demo.get("action"), reward, True))
        demos = torch.cat(parts)
        added = demos.shape[0]
        self._make_buffers(added)
        self.demo_buffer.extend(demos)
        self._demos_loaded = True
        log.info("loaded %d demo transitions from %s", added, path)
        return added

    def _transitions(self, tokens, actions, rewards, terminated: bool) -> TensorDict:  # noqa: ANN001
        cfg = self.config
        return episode_transitions(
            tokens, actions, rewards, terminated, encoder=self.encoder, history=self.history,
            n_step=cfg.n_step, gamma=cfg.gamma, store=self.store,
            mc_return=(cfg.cql_alpha > 0 and cfg.cql_calibrated) or cfg.method == "awr",
        )  # fmt: skip

    def _finish_episode(self, steps: TensorDictBase) -> None:
        """Add one complete collected episode (its rows in time order) to the buffers."""
        last = steps[-1]
        terminated = bool(last.get(("next", "terminated")).any())
        final = steps[-1:].get("next").select(*self.encoder.in_keys, strict=False)
        final_tokens = self._frame_tokens(final) if not terminated else steps[-1:].get(FRAME_TOKENS_KEY)
        tokens = torch.cat([steps.get(FRAME_TOKENS_KEY), final_tokens])
        td = self._transitions(
            tokens, steps.get("action"), steps.get(("next", "reward")).reshape(-1), terminated
        )
        self.replay.extend(td)
        if terminated:
            self.success_replay.extend(td)
        self.episodes += 1
        self.curve["frames"].append(float(self.frames))
        self.curve["success"].append(float(terminated))
        self.curve["episode_length"].append(float(steps.shape[0]))

    def _ingest(self, batch: TensorDictBase, pending: dict[int, list[TensorDictBase]]) -> int:
        """Split a collector batch into per-trajectory pieces; finished episodes go to the buffers."""
        keep = ["action", FRAME_TOKENS_KEY, ("collector", "traj_ids"), ("next", "reward"), ("next", "done"),
                ("next", "terminated"), *[("next", k) for k in self.encoder.in_keys if k != "proposals"]]  # fmt: skip
        rows = batch.select(*keep, strict=False).reshape(-1)
        ids = rows.get(("collector", "traj_ids")).reshape(-1)
        done = rows.get(("next", "done")).reshape(-1)
        start = 0
        for i in range(len(rows)):
            if i + 1 == len(rows) or ids[i + 1] != ids[i] or done[i]:
                tid = int(ids[i])
                pending.setdefault(tid, []).append(rows[start : i + 1])
                if done[i]:
                    self._finish_episode(torch.cat(pending.pop(tid)))
                start = i + 1
        return len(rows)

    # -------------------------------------------------------------- updates
    def warm_start(self) -> dict[str, float]:
        """Once, before any env step. IBRL: ``actor_pretrain_steps`` MSE steps of the RL actor on the demos,
        then ``critic_pretrain_steps`` critic-only TD steps on demo batches (see :class:`OnlineConfig`). AWR:
        ``critic_pretrain_steps`` value-only steps on demo batches. Filtered BC: nothing.
        The target actor is set to the fitted actor; the critic's target follows by Polyak as in training.
        Returns (and keeps in ``pretrain_metrics``) the last losses and the seconds spent."""
        import time

        cfg = self.config
        metrics: dict[str, float] = {"actor_steps": 0.0, "critic_steps": 0.0}
        if cfg.method == "filtered_bc" or (cfg.actor_pretrain_steps == 0 and cfg.critic_pretrain_steps == 0):
            self.pretrain_metrics = metrics
            return metrics
        if not len(self.demo_buffer):
            raise RuntimeError("warm_start() needs the demonstrations: call load_demos() first")
        if cfg.method == "awr":  # value-only steps on the demos, so the first weights read fitted values
            t0 = time.perf_counter()
            out = self._critic_steps_on_demos("value", self.awr_loss, "loss_value", self.awr_updater)
            if out is not None:
                metrics["value_loss"] = float(out["loss_value"].detach())
            metrics["critic_steps"] = float(cfg.critic_pretrain_steps)
            metrics["seconds"] = time.perf_counter() - t0
            self.pretrain_metrics = metrics
            log.info("AWR warm start: %s", {k: round(v, 4) for k, v in metrics.items()})
            return metrics
        if self.store != "embedding":
            raise NotImplementedError("the warm start reads stored embeddings (finetune_encoder=False)")
        t0 = time.perf_counter()
        opt = self.optimizers.get("actor")
        self.actor.train()
        for _ in range(cfg.actor_pretrain_steps):
            loss = self._actor_demo_sq_error("the warm start").sum(-1).mean()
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
        metrics["seconds"] = time.perf_counter() - t0
        self.pretrain_metrics = metrics
        log.info("IBRL warm start: %s", {k: round(v, 4) for k, v in metrics.items()})
        return metrics

    def _critic_steps_on_demos(self, opt: str, loss: nn.Module, key: str, updater: SoftUpdate):
        """``critic_pretrain_steps`` steps of ``loss(demo batch)[key]`` with optimiser ``opt``, each followed by
        ``updater``; returns the last loss output (None for 0 steps). The loss passes leave gradients on other
        parameters (the actor, the GMM head): every optimiser's are cleared after."""
        out = None
        for _ in range(self.config.critic_pretrain_steps):
            out = loss(self.demo_buffer.sample())
            self.optimizers[opt].zero_grad(set_to_none=True)
            out[key].backward()
            self.optimizers[opt].step()
            updater.step()
        for o in self.optimizers.values():
            o.zero_grad(set_to_none=True)
        return out

    def update(self) -> dict[str, float]:
        """One gradient update (IBRL: critic + actor + Polyak; filtered BC: one BC step)."""
        if self.config.method == "ibrl":
            batch = self.replay.sample()
            out = self.loss(batch)
            keys = ("loss_qvalue", "loss_actor", "bc_chosen_frac")
            keys += ("cql_penalty",) if self.config.cql_alpha > 0 else ()
            metrics = {k: float(out[k].detach().mean()) for k in keys}
            total = out["loss_qvalue"]
            if self.config.rl_proposal:
                actor_loss = out["loss_actor"]
                if self.config.actor_bc_alpha is not None:
                    actor_loss, metrics["actor_bc_mse"] = self._td3_bc_actor_loss(actor_loss)
                total = total + actor_loss
            if self.config.self_imitation:  # the filtered-BC step on the GMM head, same batch as the baseline
                loss_bc = self.bc_loss(self.success_replay.sample())["loss_bc"]
                metrics["loss_bc"] = float(loss_bc.detach())
                total = total + loss_bc
        elif self.config.method == "awr":  # demos + every online episode, weighted by advantage
            out = self.awr_loss(self.replay.sample())
            total = out["loss_value"] + out["loss_actor"]
            metrics = {k: float(out[k].detach()) for k in self.awr_loss.out_keys}
        else:
            batch = self.success_replay.sample()
            out = self.bc_loss(batch)
            total = out["loss_bc"]
            metrics = {"loss_bc": float(total.detach())}
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        total.backward()
        for opt in self.optimizers.values():
            opt.step()
        if self.config.method == "ibrl":
            self.target_updater.step()
            self._sync_selector()
        elif self.config.method == "awr":
            self.awr_updater.step()
        self.updates += 1
        return metrics

    def _actor_demo_sq_error(self, who: str) -> torch.Tensor:
        """(batch_size, A) squared error of the RL actor on a fresh demo batch (stored embeddings)."""
        if self.store != "embedding":
            raise NotImplementedError(f"{who} reads stored embeddings (finetune_encoder=False)")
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
        bc = self._actor_demo_sq_error("actor_bc_alpha").mean()
        q_scale = loss_actor.detach().abs().clamp_min(1e-6)
        return self.config.actor_bc_alpha * loss_actor / q_scale + bc, float(bc.detach())

    def _make_collector(self, policy: IBRLPolicy, total_frames: int):
        from torchrl.collectors import Collector, MultiSyncCollector

        cfg, pc = self.config, self.bc.policy_config
        # roll out in envs of the quality the BC policy's demos were rendered in (unknown: the default)
        quality = self.render_quality or "fast"
        fns = [
            functools.partial(make_collector_env, self.task, cfg.variant, pc.image_size, cfg.horizon,
                              cfg.seed + 1000 * self.episodes + w, ("robot0_joint_pos", "robot0_gripper_qpos"),
                              quality)
            for w in range(cfg.num_workers)
        ]  # fmt: skip
        if cfg.num_workers == 1:
            return Collector(fns[0], policy, frames_per_batch=cfg.frames_per_batch, total_frames=total_frames)
        from torchrl.weight_update import SharedMemWeightSyncScheme

        # atomic: each worker acts with a private copy of the weights that changes only when learn() calls
        # update_policy_weights_() after its updates; the default (non-atomic, torchrl 0.15) lets workers read
        # the weights in place while the optimiser writes them, so one action could mix two versions
        return MultiSyncCollector(
            fns, policy, frames_per_batch=cfg.frames_per_batch, total_frames=total_frames, num_threads=1,
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
        )  # fmt: skip

    def learn(
        self,
        total_frames: int,
        callback: Callable[[OnlineFinetuner, dict[str, float]], bool | None] | None = None,
        progress_bar: bool = True,
        *,
        checkpoint_dir: str | os.PathLike | None = None,
        checkpoint_every: int | None = None,
    ) -> OnlineFinetuner:
        """Collect and update until ``self.frames`` reaches ``total_frames`` (counted over resumes).

        ``callback(self, metrics)`` runs after each collector batch; returning False stops. With
        ``checkpoint_dir`` the full state (buffers included) is saved every ``checkpoint_every`` frames.
        """
        from tqdm.auto import tqdm

        if not self._demos_loaded and self.dataset is not None:
            self.load_demos()
        if self.pretrain_metrics is None:
            self.warm_start()
        remaining = total_frames - self.frames
        if remaining <= 0:
            return self
        policy = self.make_policy(explore=True)
        collector = self._make_collector(policy, remaining)
        bar = tqdm(
            total=total_frames, initial=self.frames, disable=not progress_bar, desc="finetune", unit="frame"
        )
        pending: dict[int, list[TensorDictBase]] = {}
        last_ckpt, metrics = self.frames, {}
        try:
            for batch in collector:
                n = self._ingest(batch, pending)
                self.frames += n
                bar.update(n)
                if self.frames >= self.config.learning_starts:
                    self._update_debt += self.config.utd * n
                    while self._update_debt >= 1:
                        metrics = self.update()
                        self._update_debt -= 1
                    collector.update_policy_weights_()
                metrics = {**metrics, "frames": float(self.frames), "episodes": float(self.episodes)}
                if self.curve["success"]:
                    metrics["success_last20"] = float(np.mean(self.curve["success"][-20:]))
                bar.set_postfix({k: f"{v:.3g}" for k, v in metrics.items() if k != "frames"})
                if checkpoint_dir is not None and self.frames - last_ckpt >= (checkpoint_every or 1):
                    self.save(checkpoint_dir)
                    last_ckpt = self.frames
                if callback is not None and callback(self, metrics) is False:
                    break
        finally:
            bar.close()
            collector.shutdown()
        return self

    # -------------------------------------------------------------- acting
    @torch.no_grad()
    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[np.ndarray, None]:
        """Actions for one or N envs (numpy obs as :meth:`viola_rl.VIOLA.predict` takes them).

        IBRL: the critic's choice between the BC proposal and the RL actor's mean (never exploration noise);
        the BC proposal is a GMM sample (``il_proposal="sample"``) unless ``deterministic``, which takes the
        most probable component's mean. Filtered BC: the BC policy, sampled unless ``deterministic``. The token
        history is kept internally and restarted where ``episode_start`` is True.
        """
        if self._eval_policy is None:
            self._eval_policy = self.make_policy(explore=False)
        pol = self._eval_policy
        pol.explore = not deterministic if self.config.method != "ibrl" else False
        pol.il_sample = self.config.il_proposal == "sample" and not deterministic
        td = self.bc.prepare_observation(observation)
        n = td.shape[0]
        starts = torch.ones(n, dtype=torch.bool) if episode_start is None else torch.as_tensor(
            np.asarray(episode_start, dtype=bool).reshape(-1)
        ).expand(n)  # fmt: skip
        td.set("is_init", starts.clone())
        self.actor.eval()
        try:
            action = pol(td).get("action").cpu().numpy()
        finally:
            self.actor.train()
        single = np.ndim(np.asarray(observation["agentview_image"])) == 3
        return (action[0] if single else action), None

    # -------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "config": self.config.to_dict(),
            "task": self.task,
            "dataset": None if self.dataset is None else str(self.dataset),
            "loss": self.loss.state_dict(),
            "awr_loss": None if self.awr_loss is None else self.awr_loss.state_dict(),
            "bc_head": self.bc_head.state_dict(),
            "encoder": self.encoder.state_dict(),
            "optimizers": {k: v.state_dict() for k, v in self.optimizers.items()},
            "counters": {
                "frames": self.frames,
                "updates": self.updates,
                "episodes": self.episodes,
                "update_debt": self._update_debt,
                "demos_loaded": self._demos_loaded,
                "pretrain": self.pretrain_metrics,
                "demo_capacity": self._demo_capacity,
            },  # fmt: skip
            "curve": {k: list(v) for k, v in self.curve.items()},
            "rng": get_rng_state(),
        }

    def save(self, path: str | os.PathLike, include_buffer: bool = True) -> Path:
        """Write ``path/`` = ``bc.pt`` (the BC agent), ``online.pt`` (everything else) and ``buffers/``."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.bc.save(path / "bc.pt")
        if include_buffer:
            tmp = Path(tempfile.mkdtemp(prefix=".buffers.", dir=path))
            for name, rb in (("demos", self.demo_buffer), ("online", self.replay.online_buffer),
                             ("success", self.success_replay.online_buffer)):  # fmt: skip
                if len(rb):
                    rb.dumps(tmp / name)
            old = path / "buffers"
            if old.exists():
                shutil.rmtree(old)
            os.replace(tmp, old)
        atomic_save(self.state_dict(), path / "online.pt")
        (path / "config.json").write_text(json.dumps(self.config.to_dict(), indent=2))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, bc_agent: Any = None, **overrides: Any) -> OnlineFinetuner:
        """Rebuild from :meth:`save` (buffers included); ``learn`` then continues from the saved frame count."""
        from viola_rl.agents.viola import VIOLA

        path = Path(path)
        state = torch.load(path / "online.pt", map_location="cpu", weights_only=True)
        if state.get("format") != FORMAT:
            raise ValueError(f"{path}/online.pt is not an OnlineFinetuner checkpoint ({FORMAT!r})")
        bc = bc_agent if bc_agent is not None else VIOLA.load(path / "bc.pt")
        cfg = OnlineConfig(**{**state["config"], **overrides})
        ft = cls(bc, state["task"], state["dataset"], cfg)
        ft.load_state_dict(state)
        ft._make_buffers(int(state["counters"]["demo_capacity"]))
        for name, rb in (("demos", ft.demo_buffer), ("online", ft.replay.online_buffer),
                         ("success", ft.success_replay.online_buffer)):  # fmt: skip
            if (path / "buffers" / name).exists():
                rb.loads(path / "buffers" / name)
        return ft

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        if self.awr_loss is not None:
            self.awr_loss.load_state_dict(state["awr_loss"])
        self.bc_head.load_state_dict(state["bc_head"])
        self.encoder.load_state_dict(state["encoder"])
        for k, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][k])
        c = state["counters"]
        self.frames, self.updates, self.episodes = int(c["frames"]), int(c["updates"]), int(c["episodes"])
        self._update_debt, self._demos_loaded = float(c["update_debt"]), bool(c["demos_loaded"])
        self.pretrain_metrics = c.get("pretrain")
        self.curve = {k: list(v) for k, v in state["curve"].items()}
        set_rng_state(state["rng"])
        self._sync_selector()


def _head_actor(head: GMMHead, action_dim: int, feature: TensorDictModuleBase | None) -> ProbabilisticActor:
    """The BC head as a ProbabilisticActor on stored features (for the filtered-BC loss)."""
    from tensordict.nn import InteractionType, TensorDictSequential
    from torchrl.data import Bounded

    mods: list[TensorDictModuleBase] = [] if feature is None else [feature]
    mods.append(TensorDictModule(head, in_keys=[EMBEDDING_KEY], out_keys=["loc", "scale", "logits"]))
    return ProbabilisticActor(
        TensorDictSequential(*mods), in_keys=["loc", "scale", "logits"], out_keys=["action"],
        spec=Bounded(-torch.ones(action_dim), torch.ones(action_dim), (action_dim,)),
        distribution_class=GMM, default_interaction_type=InteractionType.RANDOM,
    )  # fmt: skip


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="viola-rl finetune", description="Online fine-tuning (IBRL / filtered BC)"
    )
    p.add_argument("checkpoint", help="a VIOLA.save() file (bc.pt) or an OnlineFinetuner.save() directory")
    p.add_argument("--dataset", help="robomimic HDF5 demos (with obs/proposals) for the offline buffer")
    p.add_argument("--frames", type=int, required=True, help="total env steps (counted over resumes)")
    p.add_argument("--out", default="runs/finetune", help="checkpoint directory (saved with the buffers)")
    p.add_argument("--checkpoint-every", type=int, default=5000)
    for f in dataclasses.fields(OnlineConfig):
        if f.name not in ("hidden",):
            kind = (lambda v: v.lower() in ("1", "true", "yes")) if f.type in ("bool",) else None
            p.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind, default=None)
    return p


def finetune_main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``viola-rl finetune CHECKPOINT --dataset demos.hdf5 --frames 20000 [--method filtered_bc]``."""
    from viola_rl.agents.viola import VIOLA

    args = _parser().parse_args(argv)
    types = {f.name: f.type for f in dataclasses.fields(OnlineConfig)}
    overrides = {}
    for name, value in vars(args).items():
        if name in types and value is not None:
            t = types[name]
            overrides[name] = (
                int(value)
                if t in ("int", "int | None")
                else float(value)
                if t in ("float", "float | None")
                else value
            )
    src = Path(args.checkpoint)
    if src.is_dir():
        ft = OnlineFinetuner.load(src, **overrides)
    else:
        ft = OnlineFinetuner(VIOLA.load(src), dataset=args.dataset, **overrides)
    ft.learn(args.frames, checkpoint_dir=args.out, checkpoint_every=args.checkpoint_every)
    ft.save(args.out)
    logging.getLogger(__name__).info("saved %s after %d frames", args.out, ft.frames)
    return 0
