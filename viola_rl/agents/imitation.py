"""The behavioural-cloning agent every policy family shares: a stable-baselines3-style front door to training
and acting (``learn``, ``predict``, ``save``, ``load``).

Users build a family's own class (:class:`viola_rl.VIOLA`, :class:`viola_rl.VIOLAPatch`, :class:`viola_rl.BC`,
:class:`viola_rl.BCRNN`), each an :class:`ImitationAgent` with its policy fixed::

    from viola_rl import VIOLA, evaluate_policy
    model = VIOLA("sorting", dataset="data/sorting.hdf5", preset="cpu")
    model.learn()                                   # the preset's length; or total_steps= / epochs=
    model.save("sorting_viola.pt")
    model = VIOLA.load("sorting_viola.pt")
    action, state = model.predict(obs)              # one env, or a batch of envs
    agent = ImitationAgent.load("any_model.pt")     # whichever family the file holds

Observations for :meth:`ImitationAgent.predict` are dicts or TensorDicts with the TorchRL env's image and proprio keys,
for one environment or a batch of N (:mod:`viola_rl.agents.observations`). The agent keeps, per environment,
what the policy remembers between steps (:mod:`viola_rl.agents.acting`); ``episode_start`` (bool per env)
starts a new history. Weights and configs are saved to one model file (:mod:`viola_rl.agents.model_file`).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from viola_rl.agents.acting import PolicyState, ensure_eval
from viola_rl.agents.dataset_info import read_dataset_info
from viola_rl.agents.model_file import (
    read_model_file,
    read_policy_weights,
    saved_proposal_image_size,
    saved_render_quality,
    write_model_file,
)
from viola_rl.agents.observations import episode_starts, is_single, prepare_observation, propose_boxes
from viola_rl.agents.presets import TrainConfig, get_preset
from viola_rl.agents.runtime import default_eval_env, make_logger, resolve_device
from viola_rl.agents.settings import fix_family, make_policy_config, split_hyperparameters
from viola_rl.agents.trainer import Trainer
from viola_rl.agents.training import demo_windows, fill_proprio_norms, make_trainer, training_names
from viola_rl.hardware import saved_policy_config
from viola_rl.keys import ObsKeys
from viola_rl.modules import GMM, GMMHead, find_module
from viola_rl.modules.config import PolicyConfig
from viola_rl.modules.encoder import ObjectCentricEncoder
from viola_rl.proposals.rpn import saved_proposal_source

__all__ = ["ImitationAgent", "PolicyState"]

log = logging.getLogger(__name__)

#: policy family -> its agent class, filled by :meth:`ImitationAgent.__init_subclass__` as the family modules
#: (``agents/viola.py``, ``agents/baselines.py``) are imported, which ``viola_rl.agents``' ``__init__`` does first
_FAMILIES: dict[str, type[ImitationAgent]] = {}


class ImitationAgent:
    """A policy trained by behavioural cloning (GMM NLL) from a robomimic-layout dataset.

    The family is the ``policy`` setting (``"viola" | "patch" | "bc" | "bc_rnn"``). Each family is a subclass
    that fixes it and defines its network (:meth:`build_policy`), the parts acting reads and one acting step
    (:class:`~viola_rl.agents.viola.VIOLA`, :class:`~viola_rl.agents.viola.VIOLAPatch`,
    :class:`~viola_rl.agents.baselines.BC`, :class:`~viola_rl.agents.baselines.BCRNN`). Code that handles every
    family alike (tables, commands) writes ``ImitationAgent(..., policy=name)``, which builds that family's
    class, and :meth:`load` returns the class of the family a file holds.

    Args:
        env_or_task: a task name (``"sorting"``), a ``viola_envs`` TaskEnv or a ``viola_rl.envs.ViolaEnv``;
            used for the action size when there is no dataset, and by :meth:`evaluate`. May be None.
        dataset: robomimic HDF5 path with ``obs/proposals`` (see ``viola_rl.proposals``) for :meth:`learn`.
        preset: ``"paper"``, ``"cpu"`` or ``"quick"`` (:mod:`viola_rl.agents.presets`) or a TrainConfig.
        proposal_module: maps ``agentview_image`` (N, 3, H, W) to ``proposals`` when observations lack
            them; default: the shipped sim-pretrained RPN weights the training demos were proposed with (the
            dataset's ``proposal_source``, kept in the checkpoint), loaded on first need.
        obs_keys: which of the dataset's keys are the policy's cameras, arm and gripper inputs
            (:class:`viola_rl.keys.ObsKeys` or its dict; default: detected from the file).
        logger: ``"csv"`` (default), ``"tensorboard"``, ``"wandb"`` or None; logs go to ``log_dir/exp_name``.
        **hyperparameters: any :class:`TrainConfig` field (``lr``, ``total_steps``, ``batch_size``, ...) or
            field of the family's config class (:attr:`config_class`: ``image_size``, ``history``, ...). A
            setting the family lacks is refused (``BC(..., num_proposals=10)``, or in ``model=``), while a
            preset's shared ``model`` dict gives the family its own entries only.
    """

    def __init__(
        self,
        env_or_task: Any = None,
        dataset: str | os.PathLike | None = None,
        preset: str | TrainConfig = "cpu",
        *,
        proposal_module: Callable | None = None,
        logger: str | None = "csv",
        log_dir: str | os.PathLike = "runs",
        exp_name: str | None = None,
        obs_keys: ObsKeys | dict | None = None,
        **hyperparameters: Any,
    ) -> None:
        if self.policy_family is not None:
            classes = {f: c.__name__ for f, c in _FAMILIES.items()}
            preset, hyperparameters = fix_family(
                type(self).__name__, self.policy_family, preset, hyperparameters, classes
            )
        self.env = None if isinstance(env_or_task, str) else env_or_task
        self.task = env_or_task if isinstance(env_or_task, str) else getattr(env_or_task, "task", None)
        self.dataset = None if dataset is None else Path(dataset)
        train_hp, model_hp = split_hyperparameters(hyperparameters)
        # what the user sets must be the family's own settings (a preset, shared by every family, is filtered)
        where = f"{type(self).__name__}(...)"
        self.config_class.check_fields(train_hp.get("model") or {}, f"{where}'s model=")
        self.config_class.check_fields(model_hp, where)
        self.config = get_preset(preset, task=self.task, **train_hp)
        keys = obs_keys if isinstance(obs_keys, ObsKeys) or obs_keys is None else ObsKeys.from_dict(obs_keys)
        self.info = read_dataset_info(self.dataset, keys) if self.dataset is not None else {}
        #: which of the dataset's keys are the policy's inputs (robosuite / project names by default)
        self.obs_keys: ObsKeys = self.info.get("obs_keys") or keys or ObsKeys()
        #: the env the dataset names (robomimic's env_meta), for evaluating in it
        self.env_args: dict | None = self.info.get("env_args") or None
        self.task = self.task or self.info.get("task")
        self.policy_config = make_policy_config(
            self.config, model_hp, self.info, env=self.env, dataset=self.dataset, where=where
        )
        self.device = resolve_device(self.config.device)
        torch.manual_seed(self.config.seed)
        self.policy = self.build_policy(self.policy_config).to(self.device)
        self.proposal_module = proposal_module
        #: where the training demos' proposals came from (``viola-rl propose``'s ``proposal_source``, e.g.
        #: ``"sim_rpn:<weights digest>"``); acting proposes with the same weights (:meth:`get_proposal_module`)
        self.proposal_source: str | None = self.info.get("proposal_source")
        #: the side of the workspace frames those proposals were made on (the file's frames, before they are
        #: resized to the policy's ``image_size``); acting proposes on frames of this size (None: unknown, the
        #: frames acting gets)
        self.proposal_image_size: int | None = self.info.get("proposal_image_size")
        #: render quality of the training demos' frames (``viola_envs.meshes``); envs it acts in must match
        self.render_quality: str | None = self.info.get("render_quality")
        self.logger_kind, self.log_dir = logger, Path(log_dir)
        self.exp_name = (
            exp_name or f"{self.task or 'viola'}_{self.config.policy}_{time.strftime('%Y%m%d_%H%M%S')}"
        )
        self.trainer: Trainer | None = None
        self._state: PolicyState | None = None
        self._bind_parts()
        if self.policy_config.proprio_norm and self.dataset is not None:
            self._set_proprio_stats()

    #: the config class of the family a subclass trains (its registered type is the family's name,
    #: :data:`viola_rl.modules.POLICY_CONFIGS`); None: this class, which takes ``policy=``
    config_class: type[PolicyConfig] | None = None
    #: the policy family a subclass trains (``config_class.policy_type``; None: this class)
    policy_family: str | None = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "config_class" in cls.__dict__ and cls.config_class is not None:
            cls.policy_family = cls.config_class.policy_type
            _FAMILIES[cls.policy_family] = cls

    def __new__(cls, *args: Any, **kwargs: Any) -> ImitationAgent:
        """``ImitationAgent(..., policy=name)`` builds that family's class (its network, parts and acting)."""
        if cls.policy_family is None:
            preset = args[2] if len(args) > 2 else kwargs.get("preset", "cpu")
            family = kwargs.get("policy") or getattr(preset, "policy", None)
            if family is None:
                family = get_preset(preset).policy if isinstance(preset, str) else "viola"
            if family not in _FAMILIES:
                raise ValueError(f"unknown policy {family!r}; valid: {sorted(_FAMILIES)}")
            cls = _FAMILIES[family]
        return super().__new__(cls)

    # ------------------------------------------------------------------ what each family defines
    #: the parts of the network acting reads (set by :meth:`_bind_parts`; None where a family has none)
    encoder: ObjectCentricEncoder | None = None

    def build_policy(self, config: PolicyConfig) -> torch.nn.Module:
        """The family's network (a TorchRL ``ProbabilisticActor`` over a GMM, :mod:`viola_rl.modules.policies`)."""
        raise NotImplementedError

    def _bind_parts(self) -> None:
        """Find the modules acting reads in :attr:`policy` (after it is built or loaded)."""
        self.head = find_module(self.policy, GMMHead)

    def _embed(
        self, td: TensorDict, st: PolicyState, starts: torch.Tensor
    ) -> tuple[torch.Tensor, PolicyState]:
        """One control step: the embedding the GMM head reads (N, D), and the updated acting memory."""
        raise NotImplementedError

    # ------------------------------------------------------------------ construction helpers
    def _training_names(self) -> list[str]:
        return training_names(self.info, self.config.num_demos)

    def _set_proprio_stats(self) -> None:
        """Fill every :class:`ProprioNorm` of the policy from the training demos (saved with the weights)."""
        fill_proprio_norms(self.policy, self.dataset, self._training_names(), self.obs_keys)

    @property
    def uses_proposals(self) -> bool:
        return self.encoder is not None and self.encoder.uses_proposals

    # ------------------------------------------------------------------ training
    @property
    def window_length(self) -> int:
        """Steps per training window: T (``history``; BC-RNN: the chunks it acts in)."""
        return int(self.policy_config.history)

    def _sequence_data(self, names: Sequence[str]):
        return demo_windows(
            self.dataset,
            names,
            seq_len=self.window_length,
            batch_size=self.config.batch_size,
            proposals=self.uses_proposals,
            obs_keys=self.obs_keys,
            image_size=self.policy_config.image_size,
            file_image_sizes=self.info.get("image_sizes"),
        )

    def _training_data(self):
        if self.dataset is None:
            name = type(self).__name__
            raise ValueError(f"{name}.learn() needs a dataset: {name}(task, dataset='path/to/demos.hdf5')")
        names = self._training_names()
        if self.config.num_demos and len(names) < self.config.num_demos:
            log.warning(
                "dataset has %d training demos, fewer than num_demos=%d", len(names), self.config.num_demos
            )
        return self._sequence_data(names)

    def _heldout_data(self):
        """The dataset's ``mask/valid`` demos as windows, or None when it has none."""
        names = self.info.get("valid_names") or []
        return self._sequence_data(names) if names else None

    def _make_trainer(self) -> Trainer:
        return make_trainer(
            self.policy,
            self.policy_config,
            self.config,
            self._training_data(),
            self._heldout_data(),
            logger=make_logger(self.logger_kind, self.log_dir, self.exp_name),
            checkpoint_dir=self.log_dir / self.exp_name / "checkpoints",
            task=self.task,
        )

    def learn(
        self,
        total_steps: int | None = None,
        epochs: float | None = None,
        callback: Callable | None = None,
        progress_bar: bool = True,
        *,
        resume: bool | str | os.PathLike = False,
    ) -> ImitationAgent:
        """Train by behavioural cloning; the policy ends with the lowest-selection-loss weights.

        ``total_steps`` / ``epochs`` override the preset's length (total optimiser steps, counted from the
        start of the run); ``callback(trainer, metrics) -> False`` stops early; ``resume=True`` continues from
        this run's ``checkpoints/last.pt`` (or give a path).
        """
        if total_steps is not None or epochs is not None:
            self.config = self.config.replace(total_steps=total_steps, epochs=epochs or self.config.epochs)
            if self.config.total_steps is None and self.config.epochs is None:
                raise ValueError("give total_steps or epochs")
        if self.trainer is None:
            self.trainer = self._make_trainer()
        else:
            self.trainer.config = self.config
            self.trainer.total_steps = self.trainer._total_steps()
        if resume:
            path = (
                Path(resume)
                if not isinstance(resume, bool)
                else self.log_dir / self.exp_name / "checkpoints/last.pt"
            )
            if path.exists():
                self.trainer.resume(path)
            else:
                log.warning("resume requested but %s does not exist; starting from scratch", path)
        self.trainer.fit(callback=callback, progress_bar=progress_bar)
        self.trainer.load_best_into_policy()
        self.reset()
        return self

    # ------------------------------------------------------------------ acting
    def reset(self) -> None:
        """Forget the internal per-environment history (the one used when ``predict`` gets no state)."""
        self._state = None

    def get_proposal_module(self) -> torch.nn.Module:
        """The module that proposes boxes for observations without ``proposals``: the one given to the
        constructor, else the shipped sim RPN with the weights that proposed the training demos
        (:attr:`proposal_source`), for K and the frames those proposals were made on (:attr:`proposal_image_size`,
        else this policy's image size; upsampled below the RPN's 128 px, as ``viola-rl propose`` does). Built
        once, and shared by whoever acts with this policy (:class:`viola_rl.OnlineFinetuner` too)."""
        if self.proposal_module is None:
            from viola_rl.proposals.rpn import proposal_module_for

            size = self.proposal_image_size or self.policy_config.image_size
            k = self.policy_config.num_proposals
            if k is None:
                raise ValueError(f"a {type(self).__name__} policy reads no proposals (no num_proposals)")
            self.proposal_module = proposal_module_for(self.proposal_source, size, k, self.device)
        return self.proposal_module

    def _proposals_for(self, agentview: torch.Tensor) -> torch.Tensor:
        return propose_boxes(agentview, self.get_proposal_module, self.proposal_image_size)

    def prepare_observation(self, observation: Any) -> TensorDict:
        """Validate and convert an observation (:mod:`viola_rl.agents.observations`) to a (N,) TensorDict on the
        device."""
        return prepare_observation(
            observation,
            self.policy_config,
            needs_proposals=self.uses_proposals,
            device=self.device,
            propose=self._proposals_for,
        )

    @torch.no_grad()
    def predict(
        self,
        observation: Any,
        state: PolicyState | None = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, PolicyState]:
        """Actions for one or N environments: ``(actions (A,) or (N, A) float32 numpy, state)``.

        ``state=None`` uses (and updates) the agent's internal history; pass the returned state back to keep
        several independent histories. ``episode_start`` (bool or (N,) bools) restarts the history of those
        environments; a change in the number of environments restarts all. ``deterministic`` takes the most
        probable mixture component's mean instead of sampling (the paper sampled).
        """
        single = is_single(observation)
        td = self.prepare_observation(observation)
        n = td.shape[0]
        st = self._state if state is None else state
        starts = episode_starts(episode_start, n, self.device)
        if st is None or st.n_envs != n:
            st, starts = PolicyState(), torch.ones(n, dtype=torch.bool, device=self.device)
        ensure_eval(self.policy)
        emb, st = self._embed(td, st, starts)
        dist = GMM(*self.head(emb))
        action = dist.deterministic_sample if deterministic else dist.sample()
        action = action.clamp(-1.0, 1.0).float().cpu().numpy()
        if state is None:
            self._state = st
        return (action[0] if single else action), st

    @torch.no_grad()
    def action_distribution(self, window: TensorDictBase) -> GMM:
        """The policy's GMM over a (B, T) window in eval mode (every step), as training computes it."""
        ensure_eval(self.policy)
        td = window.to(self.device).clone()
        return self.policy.get_dist(td)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> Path:
        """Write weights + configs to one model file (plain tensors/dicts; ``torch.load(weights_only=True)``)."""
        best = (
            None if self.trainer is None else {"step": self.trainer.best_step, "loss": self.trainer.best_loss}
        )
        return write_model_file(
            path,
            self.policy,
            self.policy_config,
            self.config,
            task=self.task,
            dataset=self.dataset,
            proposal_source=self.proposal_source,
            render_quality=self.render_quality,
            best=best,
            obs_keys=self.obs_keys.to_dict(),
            env_args=self.env_args,
            proposal_image_size=self.proposal_image_size,
        )

    @classmethod
    def load(
        cls, path: str | os.PathLike, env: Any = None, *, device: str | None = None, **kwargs: Any
    ) -> ImitationAgent:
        """Rebuild an agent saved with :meth:`save` (``env`` for evaluation; ``device`` overrides).

        ``kwargs`` override saved settings, e.g. ``precision="fp32"`` or ``cnn_autocast=False`` to act in fp32
        whatever the hardware. The CNN trunks' precision is not taken from the file unless it was set there
        on purpose (:func:`saved_policy_config`): by default the machine that loads the policy decides.

        ``ImitationAgent.load`` returns the class of the family the file holds; a family's class
        (``VIOLA.load``) refuses a file of another family, naming the class that loads it."""
        data = read_model_file(path)
        train = dict(data["train_config"])
        if device is not None:
            train["device"] = device
        family, classes = train.get("policy", "viola"), _FAMILIES
        if cls.policy_family is not None and family != cls.policy_family:
            raise ValueError(
                f"{path} holds a policy={family!r} model, not {cls.policy_family!r}: load it with "
                f"viola_rl.{classes[family].__name__}.load or viola_rl.ImitationAgent.load"
            )
        saved = saved_policy_config(data)  # the family's fields and "type" (read_model_file: any format)
        saved.pop("type", None)
        agent = classes.get(family, cls)(
            env if env is not None else data.get("task"),
            None,
            TrainConfig.from_dict(train),
            **{**saved, **kwargs},
        )
        agent.policy.load_state_dict(data["policy"])
        agent.dataset = None if data.get("dataset") is None else Path(data["dataset"])
        agent.proposal_source = saved_proposal_source(data)
        agent.proposal_image_size = saved_proposal_image_size(data)
        agent.render_quality = saved_render_quality(data)
        agent.obs_keys = ObsKeys.from_dict(data.get("obs_keys"))
        agent.env_args = data.get("env_args")
        return agent

    def load_weights(self, path: str | os.PathLike) -> dict[str, Any]:
        """Put the policy weights of ``path`` into this agent: a trainer snapshot (``checkpoints/step_<N>.pt``),
        ``best.pt``, ``last.pt`` or a :meth:`save` file of the same architecture. Returns the file's
        ``{"step", "loss"}`` (None where it has none), e.g. to save the model of a chosen training step::

            agent = ImitationAgent.load("model.pt")
            agent.load_weights("runs/sorting_viola/checkpoints/step_002000.pt")
            agent.save("model_step2000.pt")
        """
        data = read_policy_weights(path, self.policy_config, self.config.policy)
        self.policy.load_state_dict(data["policy"])
        self.reset()
        return {"step": data.get("step"), "loss": data.get("loss")}

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, n_eval_episodes: int | None = None, variant: str = "canonical", **kwargs: Any):
        """:func:`viola_rl.evaluation.evaluate_policy` on this agent's env (or a fresh one of its task, or of
        the robosuite env its foreign dataset names, proposing on that env's frames as the demos were)."""
        from viola_rl.evaluation.rollout import evaluate_policy

        if self.env is None:
            self.env = default_eval_env(self, variant)
        env = self.env
        n = self.config.eval_episodes if n_eval_episodes is None else n_eval_episodes
        kwargs.setdefault("horizon", self.config.eval_horizon)
        return evaluate_policy(self, env, n, **kwargs)
