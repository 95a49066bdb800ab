"""``OnlineFinetuner``: what every online method shares: the interface (``learn``, ``predict``, ``save``,
``load``), collection, the update loop; the buffers live in ``data.py`` and the checkpoint in ``checkpoint.py``.

A method is a subclass that names itself (``METHOD = "awr"``) and fills in the hooks below: ``_build`` (its
networks, losses and optimisers, nothing else), ``_losses`` and ``_after_step`` (one gradient update),
``_warm_start_steps`` / ``_warm_start`` (the updates before any env step), ``make_policy`` (how it acts) and
``_network_state`` / ``_load_network_state`` / ``_network_weights`` (its part of the checkpoint and of the model
hash). ``OnlineFinetuner(bc, method="awr", ...)`` returns the subclass of that name; the package's
``__init__`` imports every method module, so each has registered itself (``__init_subclass__``) before any
``OnlineFinetuner`` is built, and this module imports none of them.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import logging
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import OfflineToOnlineReplayBuffer, ReplayBuffer
from torchrl.objectives import SoftUpdate

from viola_rl.agents.online import checkpoint, resume
from viola_rl.agents.online.common import _WindowEmbedding, make_collector
from viola_rl.agents.online.config import OnlineConfig
from viola_rl.agents.online.data import OnlineReplay
from viola_rl.modules.actor_critic import BCPolicy, WindowPolicy
from viola_rl.modules.encoder import ObjectCentricEncoder
from viola_rl.modules.gmm import GMMHead

__all__ = ["OnlineFinetuner"]

log = logging.getLogger(__name__)


class OnlineFinetuner(abc.ABC):
    """Online fine-tuning of a trained :class:`viola_rl.VIOLA` agent: IBRL, AWR or filtered BC (``method``).

    Args:
        bc_agent: the trained VIOLA or VIOLAPatch agent; its encoder is shared, not copied, and its GMM head
            is the IL proposal (and what AWR and filtered BC fine-tune).
        task: the task to collect on (default: the agent's).
        dataset: robomimic HDF5 with the demonstrations (and ``obs/proposals``) for the offline buffer.
        config: an :class:`OnlineConfig`, or pass its fields as keyword arguments.

    The object is an instance of the method's own class (``IBRLFinetuner``, ``AWRFinetuner``,
    ``FilteredBCFinetuner``), which holds only that method's networks and optimisers.
    """

    METHOD: ClassVar[str | None] = None
    _METHODS: ClassVar[dict[str, type[OnlineFinetuner]]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.METHOD is not None:
            OnlineFinetuner._METHODS[cls.METHOD] = cls

    def __new__(cls, *args: Any, **overrides: Any) -> OnlineFinetuner:
        if cls is OnlineFinetuner:  # pick the method's class (a method's class named directly is itself)
            config = overrides.get("config", args[3] if len(args) > 3 else None)
            method = overrides.get("method", config.method if config is not None else OnlineConfig.method)
            if method not in cls._METHODS:
                raise ValueError(f"method must be one of {sorted(cls._METHODS)}, got {method!r}")
            cls = cls._METHODS[method]
        return super().__new__(cls)

    def __init__(
        self,
        bc_agent: Any,
        task: str | None = None,
        dataset: str | os.PathLike | None = None,
        config: OnlineConfig | None = None,
        **overrides: Any,
    ) -> None:
        self.config = cfg = self._resolve_config(config, overrides)
        self.bc = bc_agent
        self.task = task or bc_agent.task
        self.dataset = None if dataset is None else Path(dataset)
        if bc_agent.encoder is None:
            raise ValueError(
                "OnlineFinetuner needs a VIOLA/patch agent (it reads the object-centric encoder)"
            )
        self.encoder: ObjectCentricEncoder = bc_agent.encoder
        self.bc_head: GMMHead = bc_agent.head
        self.history, self.store = (
            self.policy_config.history,
            ("tokens" if cfg.finetune_encoder else "embedding"),
        )
        torch.manual_seed(cfg.seed)
        #: stored token windows -> embedding, for the losses (only with finetune_encoder)
        self.feature = _WindowEmbedding(self.encoder) if cfg.finetune_encoder else None
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        self._build()
        if cfg.finetune_encoder:
            net = self.encoder.net
            params = [
                *net.transformer.parameters(),
                *(() if net.temporal is None else net.temporal.parameters()),
            ]
            self.optimizers["encoder"] = torch.optim.Adam(params, lr=cfg.encoder_lr)
        self.encoder.requires_grad_(cfg.finetune_encoder)
        self.encoder.eval()
        self.frames, self.updates, self.episodes = 0, 0, 0
        self._update_debt = 0.0
        self.curve: dict[str, list[float]] = {"frames": [], "success": [], "episode_length": []}
        self.data = OnlineReplay(cfg, self.encoder, self.history)
        self._demos_loaded = False
        self.pretrain_metrics: dict[str, float] | None = None
        """Set by :meth:`warm_start` (None until it ran); saved in the checkpoint, so it runs once."""
        self._proposal_module = None
        self._eval_mode(True)  # acting mode between updates: collectors copy the policy in this mode
        self._eval_policy: WindowPolicy | None = None
        self._legacy_weights: dict[str, torch.Tensor] | None = None  # see checkpoint.upgrade
        self._in_flight: dict[str, Any] | None = None  # the episode where collection stopped (resume.py)
        self._live: tuple[Any, dict] | None = None  # inside learn(): the collector and the pending rows

    @classmethod
    def _resolve_config(cls, config: OnlineConfig | None, overrides: dict[str, Any]) -> OnlineConfig:
        if cls.METHOD is not None and config is None and "method" not in overrides:
            overrides = {**overrides, "method": cls.METHOD}  # e.g. AWRFinetuner(bc): method="awr"
        cfg = dataclasses.replace(config or OnlineConfig(), **overrides)
        if cls.METHOD is not None and cfg.method != cls.METHOD:
            raise ValueError(
                f"{cls.__name__} runs method={cls.METHOD!r}, got method={cfg.method!r}: build "
                f"OnlineFinetuner(..., method={cfg.method!r}) instead"
            )
        return cfg

    # -------------------------------------------------------------- what a method defines
    @abc.abstractmethod
    def _build(self) -> None:
        """Build the method's networks, losses and optimisers (into ``self.optimizers``)."""

    @abc.abstractmethod
    def _losses(self) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss of one update (every optimiser steps on its gradient) and its metrics."""

    def _after_step(self) -> None:  # noqa: B027 (an optional hook)
        """After the optimisers stepped (target networks follow here)."""

    def _warm_start_steps(self) -> bool:
        """Whether the warm start takes any gradient step (then it needs the demos)."""
        return False

    def _warm_start(self) -> dict[str, float]:
        """The warm start's steps on demo batches; returns their metrics."""
        return {}

    def _network_state(self) -> dict[str, Any]:
        """The method's own modules, for the checkpoint's ``networks``."""
        return {}

    def _load_network_state(self, networks: dict[str, Any]) -> None:  # noqa: B027 (an optional hook)
        """Inverse of :meth:`_network_state`."""

    def _network_weights(self) -> dict[str, torch.Tensor]:
        """The method's own weights for :meth:`weights` (beyond the BC policy's)."""
        return {}

    def _set_predict_mode(self, policy: WindowPolicy, deterministic: bool) -> None:
        """How the acting policy samples in :meth:`predict` (BC methods: the GMM, unless deterministic)."""
        policy.explore = not deterministic

    def _eval_mode(self, on: bool) -> None:  # noqa: B027 (an optional hook)
        """Put the method's own networks in acting mode (``on``: eval, no dropout) or training mode; the agent
        is in acting mode except inside :meth:`_training_mode` (updates and the warm start)."""

    def make_policy(self, explore: bool = True) -> WindowPolicy:
        """The acting policy (shares every module with this agent): here the BC policy's GMM head, sampled
        while ``explore`` is on, else its most probable component's mean."""
        return BCPolicy(self.encoder, self.bc_head, history=self.history, explore=explore)

    # -------------------------------------------------------------- properties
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
        """The BC agent's policy config (:class:`~viola_rl.modules.VIOLAConfig` or ``VIOLAPatchConfig``)."""
        return self.bc.policy_config

    @property
    def proposal_module(self) -> nn.Module | None:
        """The collector envs' proposal module (their ``ProposalTransform``; None: the policy reads none)."""
        if not self.encoder.uses_proposals:
            return None
        if self._proposal_module is None:
            # the BC agent's own (for 64 px frames: the RPN on upsampled frames, as for the training demos);
            # a bare RPN on the small frames proposes other boxes, and the policy then failed every episode
            self._proposal_module = self.bc.get_proposal_module()
        return self._proposal_module

    def weights(self) -> dict[str, torch.Tensor]:
        """Every weight of the model: the BC policy's (encoder and GMM head) under ``bc.``, and the method's own
        networks (IBRL's actor and critics, current and target, under ``online.``; AWR's value critic and the
        head under ``awr.``). :func:`viola_rl.evaluation.results.model_record` hashes them to tell two
        fine-tuned models apart."""
        return {
            **{f"bc.{k}": v for k, v in self.bc.policy.state_dict().items()},
            **self._network_weights(),
            **(self._legacy_weights or {}),
        }

    # -------------------------------------------------------------- data (the buffers: data.py)
    @property
    def demo_buffer(self) -> ReplayBuffer:
        """The demonstrations (the offline part of both mixes)."""
        return self.data.demo_buffer

    @property
    def replay(self) -> OfflineToOnlineReplayBuffer:
        """Demos mixed with every online episode."""
        return self.data.replay

    @property
    def success_replay(self) -> OfflineToOnlineReplayBuffer:
        """Demos mixed with the successful online episodes."""
        return self.data.success_replay

    def load_demos(self, dataset: str | os.PathLike | None = None) -> int:
        """Encode the demonstrations once and fill the offline buffer; returns the transitions added."""
        path = Path(dataset) if dataset is not None else self.dataset
        if path is None:
            raise ValueError(
                "no demonstrations: OnlineFinetuner(..., dataset='demos.hdf5') or load_demos(path)"
            )
        added = self.data.load_demos(path, self.policy_config.num_proposals)
        self._demos_loaded = True
        return added

    def _ingest(self, batch: TensorDictBase, pending: dict[int, list[TensorDictBase]]) -> int:
        """Add a collector batch's finished episodes to the buffers and the learning curve; returns its rows."""
        n, finished = self.data.ingest(batch, pending)
        for length, success in finished:
            self.episodes += 1
            self.curve["frames"].append(float(self.frames))
            self.curve["success"].append(float(success))
            self.curve["episode_length"].append(float(length))
        return n

    # -------------------------------------------------------------- updates
    def warm_start(self) -> dict[str, float]:
        """Once, before any env step: the method's updates on demo batches (IBRL: actor then critic
        pretraining; AWR: value-only steps; filtered BC: none). Returns (and keeps in ``pretrain_metrics``)
        the last losses and the seconds spent."""
        metrics: dict[str, float] = {"actor_steps": 0.0, "critic_steps": 0.0}
        if self._warm_start_steps():
            if not len(self.demo_buffer):
                raise RuntimeError("warm_start() needs the demonstrations: call load_demos() first")
            t0 = time.perf_counter()
            with self._training_mode():
                metrics.update(self._warm_start())
            metrics["seconds"] = time.perf_counter() - t0
            log.info("%s warm start: %s", self.config.method, {k: round(v, 4) for k, v in metrics.items()})
        self.pretrain_metrics = metrics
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

    @contextlib.contextmanager
    def _training_mode(self) -> Iterator[None]:
        """The networks in training mode (the RL actor's dropout on) for an update, back in acting mode after:
        the collectors' policy (in-process, or copied into worker processes when they start) always acts
        with dropout off, as IBRL acts."""
        self._eval_mode(False)
        try:
            yield
        finally:
            self._eval_mode(True)

    def update(self) -> dict[str, float]:
        """One gradient update: the method's loss, every optimiser's step, then its targets."""
        with self._training_mode():
            total, metrics = self._losses()
            for opt in self.optimizers.values():
                opt.zero_grad(set_to_none=True)
            total.backward()
            for opt in self.optimizers.values():
                opt.step()
        self._after_step()
        self.updates += 1
        return metrics

    # -------------------------------------------------------------- collection
    def _make_collector(self, policy: WindowPolicy, total_frames: int):
        # roll out in envs of the quality the BC policy's demos were rendered in (unknown: the default)
        # a VIOLA policy reads `proposals`: every env proposes them with the BC agent's own module
        cfg, module = self.config, self.proposal_module
        proposals = None if module is None else (module, int(self.policy_config.num_proposals))
        return make_collector(
            policy, total_frames, self.task, cfg, self.policy_config.image_size,
            seed=cfg.seed + 1000 * self.episodes, render_quality=self.render_quality or "fast",
            proposals=proposals,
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
        ``checkpoint_dir`` the full state (buffers included) is saved every ``checkpoint_every`` frames. The
        episodes in flight where it stops are kept (and saved): a later ``learn`` goes on with them (``resume.py``).
        """
        from tqdm.auto import tqdm

        if not self._demos_loaded and self.dataset is not None:
            self.load_demos()
        if self.pretrain_metrics is None:
            self.warm_start()
        remaining = total_frames - self.frames
        if remaining <= 0:
            return self
        if self.config.utd > 0 and not len(self.demo_buffer):  # else the first update fails, after env steps
            raise RuntimeError(
                "learn() updates on batches that mix demonstrations in, and the offline buffer is empty: "
                "build with OnlineFinetuner(..., dataset='demos.hdf5') or call load_demos(path) first"
            )
        policy = self.make_policy(explore=True)
        collector = self._make_collector(policy, remaining)
        bar = tqdm(
            total=total_frames, initial=self.frames, disable=not progress_bar, desc="finetune", unit="frame"
        )
        last_ckpt, metrics, started = self.frames, {}, False
        try:
            pending = resume.restore(collector, self._in_flight)
            self._live = (collector, pending)
            for batch in collector:
                started = True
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
                if (callback is not None and callback(self, metrics) is False) or self.frames >= total_frames:
                    break  # before the iterator ends: a RayCollector's end shuts down its actors (and states)
            self._in_flight = resume.snapshot(collector, pending)
        except BaseException:
            self._in_flight = None if started else self._in_flight  # mid-batch: the in-flight state is gone
            raise
        finally:
            self._live = None
            bar.close()
            collector.shutdown()
        return self

    # -------------------------------------------------------------- acting
    @torch.no_grad()
    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[np.ndarray, None]:
        """Actions for one or N envs (numpy obs as :meth:`viola_rl.VIOLA.predict` takes them).

        IBRL: the critic's choice between the BC proposal (a GMM sample with ``il_proposal="sample"``, the
        most probable mean if ``deterministic``) and the RL actor's mean (no noise). AWR and filtered BC: the
        BC policy, sampled unless ``deterministic``. The token history restarts where ``episode_start``.
        """
        if self._eval_policy is None:
            self._eval_policy = self.make_policy(explore=False)
        pol = self._eval_policy
        self._set_predict_mode(pol, deterministic)
        td = self.bc.prepare_observation(observation)
        n = td.shape[0]
        starts = torch.ones(n, dtype=torch.bool) if episode_start is None else torch.as_tensor(
            np.asarray(episode_start, dtype=bool).reshape(-1)
        ).expand(n)  # fmt: skip
        td.set("is_init", starts.clone())
        action = pol(td).get("action").cpu().numpy()  # acting mode: see _training_mode
        single = np.ndim(np.asarray(observation["agentview_image"])) == 3
        return (action[0] if single else action), None

    # -------------------------------------------------------------- persistence (layout: checkpoint.py)
    def state_dict(self) -> dict[str, Any]:
        """Everything but the BC agent and the buffers (``online.pt``; layout in ``checkpoint.py``)."""
        return checkpoint.finetuner_state(self)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (format 3, or an older one as older versions wrote it)."""
        checkpoint.restore(self, state)

    def save(self, path: str | os.PathLike, include_buffer: bool = True) -> Path:
        """Write ``path/`` = ``bc.pt`` (the BC agent), ``online.pt`` (everything else) and ``buffers/``."""
        return checkpoint.save(self, path, include_buffer)

    @classmethod
    def load(cls, path: str | os.PathLike, bc_agent: Any = None, **overrides: Any) -> OnlineFinetuner:
        """Rebuild from :meth:`save` (buffers included; older formats too: ``checkpoint.upgrade``); ``learn``
        then continues from the saved frame count and the episode in flight (``resume.py``)."""
        from viola_rl.agents.imitation import ImitationAgent

        path = Path(path)
        state = checkpoint.read(path)
        if overrides.get("method", state["method"]) != state["method"]:
            raise ValueError(
                f"{path} holds a method={state['method']!r} fine-tuner, not {overrides['method']!r}; it loads only "
                f"as that method: OnlineFinetuner.load(path) without method="
            )
        bc = bc_agent if bc_agent is not None else ImitationAgent.load(path / "bc.pt")
        ft = cls(bc, state["task"], state["dataset"], OnlineConfig(**{**state["config"], **overrides}))
        ft.load_state_dict(state)
        checkpoint.load_buffers(ft, path, int(state["counters"]["demo_capacity"]))
        return ft
