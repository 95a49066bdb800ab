"""``OnlineConfig``: every setting of online fine-tuning, checked when it is built.

One dataclass for the three methods, so a checkpoint's ``config.json`` and a results file's ``online_config`` keep
one layout whatever the method. Settings that only one method reads are documented as such and ignored by the
others (``examples/online_finetune.py`` passes the same warm-start arguments to every method); combinations that
some later step could not run are refused here, in ``__post_init__``, before any network is built.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["METHODS", "OnlineConfig"]

#: the online methods; each has its own module in this package (``ibrl.py``, ``awr.py``, ``filtered_bc.py``)
METHODS = ("ibrl", "filtered_bc", "awr")


@dataclass
class OnlineConfig:
    """Settings of online fine-tuning; the defaults are IBRL's published ones."""

    method: Literal["ibrl", "filtered_bc", "awr"] = "ibrl"
    """``"ibrl"``: the critic's choice between BC and RL proposals (see ``rl_proposal``, ``il_samples``);
    ``"filtered_bc"``: BC on demos + successful episodes; ``"awr"``: advantage-weighted BC of the GMM head on
    demos + every online episode, with a state-value critic (:class:`~viola_rl.objectives.awr.AWRLoss`).
    The default stays IBRL's; how the three compare is indexed in ``results/README.md``."""
    variant: str = "canonical"
    horizon: int | None = None
    """Episode length while collecting (None: the task's evaluation horizon)."""
    num_workers: int = 2
    """Collector processes (1: in-process ``Collector``; more: a ``MultiSyncCollector``), or with
    ``collector="ray"`` Ray actors; a checkpoint holds every env's episode in flight and a resume with as many
    workers continues them exactly (``resume.py``), on Ray actors too."""
    collector: Literal["local", "ray"] = "local"
    """``"local"``: TorchRL's ``Collector`` / ``MultiSyncCollector`` on this machine; ``"ray"``: its
    ``RayCollector`` on a Ray cluster (``pip install -e ".[distributed]"``), weights synced each round
    (:mod:`viola_rl.agents.online.ray_collector`)."""
    ray_address: str | None = None
    """With ``collector="ray"``: the cluster's address (None: a local cluster, or the one ``RAY_ADDRESS`` names)."""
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
    BC proposal on most states (``docs/architecture.md``, "Warm start"). Ignored by AWR and filtered BC."""
    critic_pretrain_steps: int = 0
    """Warm start, after the actor's: critic-only TD updates (IBRL targets) on demo batches, so the selector's
    first scores come from a critic that has seen the demos' returns. AWR: value-only steps on demo batches.
    Ignored by filtered BC."""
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
    """Adam learning rate of the actor, the critics and (filtered BC, AWR, self-imitation) the BC head."""
    finetune_encoder: bool = False
    encoder_lr: float = 1e-4
    bootstrap: Literal["ibrl", "ibrl_soft", "td3"] = "ibrl"
    """How the acting policy and the TD target pick the action: IBRL's greedy choice by the critic between the
    BC proposal and the RL actor's (``"ibrl"``), soft IBRL's softmax(soft_beta * Q) draw (``"ibrl_soft"``), or
    the RL actor alone (``"td3"``; with ``residual_scale`` this is residual RL on top of the BC policy)."""
    residual_scale: float | None = None
    """None: the RL actor proposes an action of its own (IBRL). A number in (0, 2]: the RL actor is a residual
    correction of the BC proposal, ``a_IL + residual_scale * tanh(MLP([s, a_IL]))``, zero at the start (see
    :class:`~viola_rl.modules.actor_critic.ResidualActorNet`); it keeps the BC policy's sampling, which a
    deterministic actor loses."""
    steer_shift: float | None = None
    """None: no steering. A number in (0, 3]: the RL actor steers the frozen BC mixture from the inside (DSRL's
    latent-space idea for the GMM: :class:`~viola_rl.modules.actor_critic.SteeredGMMActorNet`). It shifts each
    component's latent noise by at most this many of that component's standard deviations, and the component
    logits by at most ``steer_logit_shift``. It starts as the BC policy itself, sampling included, and never
    leaves the mixture's support. With ``bootstrap="td3"`` it acts alone; with ``"ibrl"`` the critic also
    weighs the BC draws against it. Needs ``rl_proposal``, no ``residual_scale``, no actor warm start and no
    ``actor_bc_alpha`` (it starts as the BC policy; there is nothing to fit)."""
    steer_logit_shift: float = 2.0
    """With ``steer_shift``: the largest change, in logits, the actor makes to each component's weight."""
    il_proposal: Literal["sample", "mode"] = "sample"
    """IBRL's BC proposal, for acting and in the TD target: a draw from the BC policy's GMM (the way the BC
    policy acts, and is evaluated in the paper) or its most probable component's mean (IBRL's deterministic
    IL policy). ``sample`` by default: a GMM policy's mode can act far worse than its samples (the Sorting
    comparison is in ``docs/architecture.md``)."""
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
    cql_precision: Literal["fp32", "auto"] = "fp32"
    """With ``cql_alpha``: the precision of the conservative term's out-of-data Q values, most of an update's
    critic work (8 actions per state with ``cql_actions=4``, each head, forward and backward). ``"fp32"``: full
    precision. ``"auto"``: bf16 autocast where the hardware has bf16 kernels (a CPU with AMX or AVX-512-bf16,
    or CUDA: :func:`viola_rl.hardware.autocast_dtype`), fp32 elsewhere. The TD term, the targets and acting
    stay fp32 either way. On Sorting's demos a critic warm-started with ``"auto"`` ranked BC draws as the
    fp32 one did (``results/critic_pretrain_sorting_bf16.md``). ``"fp32"`` stays the default while the online
    runs that started with it are compared."""
    cql_calibrated: bool = True
    """With ``cql_alpha``: Cal-QL's lower bound, the out-of-data values in that term are raised to at least the
    state's Monte-Carlo return (stored with every transition as ``mc_return``)."""
    offline_fraction: float = 0.5
    """Share of each batch drawn from the demonstrations."""
    online_capacity: int = 200_000
    num_demos: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        self._check_choices()
        self._check_ranges()
        self._check_combinations()
        self.hidden = tuple(int(h) for h in self.hidden)

    def _check_choices(self) -> None:
        for name, allowed in (
            ("method", METHODS),
            ("collector", ("local", "ray")),
            ("awr_target", ("mc", "td")),
            ("bootstrap", ("ibrl", "ibrl_soft", "td3")),
            ("il_proposal", ("sample", "mode")),
            ("cql_precision", ("fp32", "auto")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"OnlineConfig.{name} must be one of {', '.join(map(repr, allowed))}; "
                    f"got {getattr(self, name)!r}"
                )

    def _check_ranges(self) -> None:
        for name in ("num_workers", "frames_per_batch", "batch_size", "n_step", "online_capacity",
                     "cql_actions", "il_samples"):  # fmt: skip
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"OnlineConfig.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("actor_pretrain_steps", "critic_pretrain_steps", "learning_starts"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"OnlineConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("horizon", "num_demos"):  # else the collector's envs / load_demos fail inside learn()
            if getattr(self, name) is not None and int(getattr(self, name)) <= 0:
                raise ValueError(f"OnlineConfig.{name} must be positive or None, got {getattr(self, name)!r}")
        if any(int(h) <= 0 for h in self.hidden):
            raise ValueError(f"OnlineConfig.hidden must hold positive layer widths, got {self.hidden!r}")
        if not 0 <= self.actor_dropout < 1:
            raise ValueError(f"OnlineConfig.actor_dropout must be in [0, 1), got {self.actor_dropout!r}")
        if not (self.lr > 0 and self.encoder_lr > 0):
            raise ValueError(f"need lr > 0 and encoder_lr > 0; got {self.lr!r}, {self.encoder_lr!r}")
        if not 0 < self.tau <= 1:
            raise ValueError(
                f"OnlineConfig.tau (Polyak rate of the targets) must be in (0, 1], got {self.tau!r}"
            )
        if self.sigma < 0 or self.noise_clip < 0 or not self.soft_beta > 0:
            raise ValueError(
                f"need sigma >= 0, noise_clip >= 0 and soft_beta > 0; got {self.sigma!r}, {self.noise_clip!r}, "
                f"{self.soft_beta!r}"
            )
        if not self.awr_beta > 0 or self.awr_max_weight < 1:
            raise ValueError(
                f"need awr_beta > 0 and awr_max_weight >= 1, got {self.awr_beta!r}, {self.awr_max_weight!r}"
            )
        if self.residual_scale is not None and not 0 < self.residual_scale <= 2:
            raise ValueError(
                f"OnlineConfig.residual_scale must be in (0, 2] (actions lie in [-1, 1]) or None, "
                f"got {self.residual_scale!r}"
            )
        if self.steer_shift is not None and not 0 < self.steer_shift <= 3:
            raise ValueError(
                "OnlineConfig.steer_shift (component standard deviations) must be in (0, 3] or None, "
                f"got {self.steer_shift!r}"
            )
        if not 0 <= self.steer_logit_shift <= 10:
            raise ValueError(
                f"OnlineConfig.steer_logit_shift must be in [0, 10], got {self.steer_logit_shift!r}"
            )
        if self.cql_alpha < 0:
            raise ValueError(f"OnlineConfig.cql_alpha must be >= 0, got {self.cql_alpha!r}")
        if self.actor_bc_alpha is not None and not self.actor_bc_alpha > 0:
            raise ValueError(f"OnlineConfig.actor_bc_alpha must be > 0 or None, got {self.actor_bc_alpha!r}")
        if self.utd < 0 or not 0 < self.offline_fraction < 1 or not 0 < self.gamma <= 1:
            raise ValueError(
                f"need utd >= 0, 0 < offline_fraction < 1, 0 < gamma <= 1; got {self.utd}, "
                f"{self.offline_fraction}, {self.gamma}"
            )

    def _check_combinations(self) -> None:
        """Combinations no method can run: refused here rather than when ``learn()`` reaches them."""
        if self.method == "awr" and self.finetune_encoder:
            raise ValueError(
                "method='awr' reads stored embeddings: it needs finetune_encoder=False (or use method='ibrl' "
                "or 'filtered_bc' to train the encoder)"
            )
        if not self.rl_proposal and (
            self.bootstrap == "td3" or self.residual_scale is not None or self.actor_pretrain_steps
        ):
            raise ValueError(
                "OnlineConfig.rl_proposal=False (no RL actor) needs bootstrap 'ibrl' or 'ibrl_soft', no "
                f"residual_scale and actor_pretrain_steps=0; got bootstrap={self.bootstrap!r}, "
                f"residual_scale={self.residual_scale!r}, actor_pretrain_steps={self.actor_pretrain_steps!r}"
            )
        if self.steer_shift is not None and (
            not self.rl_proposal or self.residual_scale is not None or self.actor_pretrain_steps
            or self.actor_bc_alpha is not None
        ):  # fmt: skip
            raise ValueError(
                "OnlineConfig.steer_shift (an actor steering the BC mixture, which starts as the BC policy) needs "
                "rl_proposal=True, no residual_scale, actor_pretrain_steps=0 and actor_bc_alpha=None; got "
                f"rl_proposal={self.rl_proposal!r}, residual_scale={self.residual_scale!r}, "
                f"actor_pretrain_steps={self.actor_pretrain_steps!r}, actor_bc_alpha={self.actor_bc_alpha!r}"
            )
        if self.method != "ibrl" or not self.finetune_encoder:
            return
        # with finetune_encoder the buffers hold token windows, not embeddings; the warm start and TD3+BC's
        # demo term fit the actor / critic on stored embeddings, so they have nothing to read
        if self.actor_pretrain_steps or self.critic_pretrain_steps:
            raise ValueError(
                "the IBRL warm start (actor_pretrain_steps, critic_pretrain_steps) reads stored embeddings, but "
                "finetune_encoder=True stores token windows: set both to 0 or finetune_encoder=False; got "
                f"actor_pretrain_steps={self.actor_pretrain_steps!r}, "
                f"critic_pretrain_steps={self.critic_pretrain_steps!r}"
            )
        if self.actor_bc_alpha is not None and self.rl_proposal:
            raise ValueError(
                "actor_bc_alpha (TD3+BC's demo term) reads stored embeddings, but finetune_encoder=True stores "
                f"token windows: set actor_bc_alpha=None or finetune_encoder=False; got {self.actor_bc_alpha!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d
