"""The VIOLA agent: a stable-baselines3-style front door to training and acting.

::

    from viola_rl import VIOLA, evaluate_policy
    model = VIOLA("sorting", dataset="data/sorting.hdf5", preset="cpu")
    model.learn()                                   # the preset's length; or total_steps= / epochs=
    model.save("sorting_viola.pt")
    model = VIOLA.load("sorting_viola.pt")
    action, state = model.predict(obs)              # one env, or a batch of envs

Observations for :meth:`VIOLA.predict` are a dict (numpy arrays or torch tensors) or a TensorDict with the
TorchRL env's keys: ``agentview_image`` and ``robot0_eye_in_hand_image`` uint8, either CHW ``(3, H, W)``
(TorchRL env, datasets) or HWC ``(H, W, 3)`` (robosuite / ``viola_envs``), ``robot0_joint_pos`` (7,),
``robot0_gripper_qpos`` (2,), and optionally ``proposals`` (K, 4) XYXY pixels; without ``proposals`` the
agent runs its proposal module (the shipped sim-pretrained RPN whose weights made the training demos'
proposals, see :meth:`VIOLA.get_proposal_module`) on the agentview image. A leading batch
dimension (N environments) is optional on every key. Other keys are ignored.

History: the agent keeps, per environment, the last ``history`` per-step token sets of its encoder, so each
call encodes only the new frame; ``episode_start`` (bool per env) starts a new history. A new episode's
window is left-padded with its first frame and masked, exactly as training windows are.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from viola_rl.agents.presets import TrainConfig, get_preset
from viola_rl.agents.trainer import Trainer, atomic_save, make_logger, resolve_device
from viola_rl.hardware import cnn_autocast_for, saved_policy_config
from viola_rl.modules import (
    GMM,
    BCRNNNet,
    GMMHead,
    ImageProprioNet,
    ObjectCentricEncoder,
    PolicyConfig,
    ProprioNorm,
    find_module,
    make_bc_actor,
    make_bc_rnn_actor,
    make_patch_actor,
    make_viola_actor,
)
from viola_rl.proposals.rpn import saved_proposal_source

__all__ = ["VIOLA", "PolicyState"]

log = logging.getLogger(__name__)

IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")
PROPRIO_KEYS = ("robot0_joint_pos", "robot0_gripper_qpos")
FORMAT = "viola_rl.VIOLA/1"
_BUILDERS = {
    "viola": make_viola_actor,
    "patch": make_patch_actor,
    "bc": make_bc_actor,
    "bc_rnn": make_bc_rnn_actor,
}


@dataclass
class PolicyState:
    """Per-environment acting memory (what ``predict`` returns as ``state``).

    ``tokens`` (N, T, N_tok, D): the cached per-step encodings of the last T frames (VIOLA / Patch / BC);
    ``length`` (N,): real frames in the window; ``rnn`` the LSTM state and ``count`` the per-env step count
    (BC-RNN, reset every ``rnn_horizon`` steps as robomimic does).
    """

    tokens: torch.Tensor | None = None
    length: torch.Tensor | None = None
    rnn: tuple[torch.Tensor, torch.Tensor] | None = None
    count: torch.Tensor | None = None

    @property
    def n_envs(self) -> int:
        ref = self.length if self.length is not None else self.count
        return 0 if ref is None else int(ref.shape[0])


def _attr_str(value: Any) -> str | None:
    if value is None:
        return None
    return value.decode() if isinstance(value, bytes) else str(value)


def saved_render_quality(data: Mapping[str, Any]) -> str | None:
    """The render quality a :meth:`VIOLA.save` payload was trained on; files saved before checkpoints recorded
    it take their dataset's (``"full"``, the only quality then, when the dataset is gone too)."""
    quality = data.get("render_quality")
    if quality is None and "render_quality" not in data:
        dataset = data.get("dataset")
        if dataset is not None and Path(dataset).exists():
            quality = _dataset_info(dataset).get("render_quality")
        quality = quality or "full"
    return quality


def _split_hyperparameters(hp: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    model_fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    train, model = {}, {}
    for key, value in hp.items():
        if key in train_fields:
            train[key] = value
        elif key in model_fields:
            model[key] = value
        else:
            raise TypeError(
                f"unknown hyperparameter {key!r}; training settings: {sorted(train_fields)}; "
                f"model settings: {sorted(model_fields)}"
            )
    return train, model


def _render_quality(env_kwargs: Mapping[str, Any]) -> str | None:
    """The render quality a dataset's frames were made with: its ``env_kwargs`` say; a file of one of the
    project's tasks written before render qualities existed was rendered with robosuite's full meshes; for
    other envs it is unknown (None)."""
    from viola_envs.core import TASKS

    quality = env_kwargs.get("render_quality")
    if quality is None and env_kwargs.get("task") in TASKS:
        quality = "full"
    return quality


def _dataset_info(path: str | os.PathLike) -> dict[str, Any]:
    """Image size, action/proprio sizes, K and split names of a robomimic HDF5 file."""
    from viola_rl.data.hdf5 import demo_names, open_dataset

    with open_dataset(path) as f:
        names = demo_names(f, "train") if "mask" in f and "train" in f["mask"] else demo_names(f)
        obs = f["data"][names[0]]["obs"]
        missing = [k for k in (*IMAGE_KEYS, *PROPRIO_KEYS) if k not in obs]
        if missing:
            raise KeyError(f"{path}: demos lack observation keys {missing} (have {sorted(obs.keys())})")
        env_args = json.loads(f["data"].attrs.get("env_args", "{}") or "{}")
        valid = demo_names(f, "valid") if "mask" in f and "valid" in f["mask"] else []
        return {
            "names": names,
            "valid_names": [n for n in valid if n not in set(names)],
            "image_size": int(obs[IMAGE_KEYS[0]].shape[1]),
            "action_dim": int(f["data"][names[0]]["actions"].shape[-1]),
            "joint_dim": int(obs[PROPRIO_KEYS[0]].shape[-1]),
            "gripper_dim": int(obs[PROPRIO_KEYS[1]].shape[-1]),
            "num_proposals": int(obs["proposals"].shape[1]) if "proposals" in obs else None,
            "proposal_source": _attr_str(f["data"].attrs.get("proposal_source")),
            "task": env_args.get("env_kwargs", {}).get("task"),
            "render_quality": _render_quality(env_args.get("env_kwargs", {})),
        }


class VIOLA:
    """Object-centric imitation policy (or a baseline: ``policy="bc" | "bc_rnn" | "patch"``).

    Args:
        env_or_task: a task name (``"sorting"``), a ``viola_envs`` TaskEnv or a ``viola_rl.envs.ViolaEnv``;
            used for the action size when there is no dataset, and by :meth:`evaluate`. May be None.
        dataset: robomimic HDF5 path with ``obs/proposals`` (see ``viola_rl.proposals``) for :meth:`learn`.
        preset: ``"paper"``, ``"cpu"`` or ``"quick"`` (:mod:`viola_rl.agents.presets`) or a TrainConfig.
        proposal_module: maps ``agentview_image`` (N, 3, H, W) to ``proposals`` when observations lack
            them; default: the shipped sim-pretrained RPN weights the training demos were proposed with (the
            dataset's ``proposal_source``, kept in the checkpoint), loaded on first need.
        logger: ``"csv"`` (default), ``"tensorboard"``, ``"wandb"`` or None; logs go to ``log_dir/exp_name``.
        **hyperparameters: any :class:`TrainConfig` field (``lr``, ``total_steps``, ``image_size``, ...) or
            :class:`viola_rl.modules.PolicyConfig` field (``num_layers``, ``embed_dim``, ...).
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
        **hyperparameters: Any,
    ) -> None:
        self.env = None if isinstance(env_or_task, str) else env_or_task
        self.task = env_or_task if isinstance(env_or_task, str) else getattr(env_or_task, "task", None)
        self.dataset = None if dataset is None else Path(dataset)
        train_hp, model_hp = _split_hyperparameters(hyperparameters)
        self.config = get_preset(preset, task=self.task, **train_hp)
        self.info = _dataset_info(self.dataset) if self.dataset is not None else {}
        self.task = self.task or self.info.get("task")
        self.policy_config = self._make_policy_config(model_hp)
        self.device = resolve_device(self.config.device)
        torch.manual_seed(self.config.seed)
        self.policy = _BUILDERS[self.config.policy](self.policy_config).to(self.device)
        self.proposal_module = proposal_module
        #: where the training demos' proposals came from (``viola-rl propose``'s ``proposal_source``, e.g.
        #: ``"sim_rpn:<weights digest>"``); acting proposes with the same weights (:meth:`get_proposal_module`)
        self.proposal_source: str | None = self.info.get("proposal_source")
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

    # ------------------------------------------------------------------ construction helpers
    def _make_policy_config(self, model_hp: dict[str, Any]) -> PolicyConfig:
        cfg = self.config
        kwargs: dict[str, Any] = {**cfg.model, **model_hp}
        kwargs.setdefault("image_size", cfg.image_size)
        kwargs.setdefault("num_proposals", cfg.num_proposals)
        kwargs.setdefault("history", cfg.history)
        # BC-RNN trains on windows as long as the chunks it acts in (robomimic: seq_length = rnn.horizon); one
        # number, the window length T, unless rnn_horizon is set on purpose
        kwargs.setdefault("rnn_horizon", cfg.history)
        # the paper used random erasing for VIOLA and its variants only (it hurt BC-RNN); record what is applied
        kwargs.setdefault("random_erasing", cfg.random_erasing and cfg.policy in ("viola", "patch"))
        kwargs.setdefault("channels_last", cfg.channels_last)
        kwargs.setdefault("cnn_autocast", cnn_autocast_for(cfg.precision))
        for key in ("action_dim", "joint_dim", "gripper_dim"):
            if key in self.info:
                kwargs.setdefault(key, self.info[key])
        if "action_dim" not in kwargs and self.env is not None:
            kwargs["action_dim"] = int(getattr(self.env, "task_env", self.env).action_dim)
        if "action_dim" not in kwargs:
            kwargs["action_dim"] = 4  # OSC_POSITION, the authors' controller
        if self.info and self.info["image_size"] != kwargs["image_size"]:
            raise ValueError(
                f"dataset {self.dataset} has {self.info['image_size']} px images but image_size="
                f"{kwargs['image_size']}; collect at that size or pass image_size={self.info['image_size']}"
            )
        k_data = self.info.get("num_proposals")
        if cfg.policy == "viola" and self.info and (k_data is None or k_data < kwargs["num_proposals"]):
            raise ValueError(
                f"dataset {self.dataset} has {k_data} proposals per frame, the policy needs "
                f"{kwargs['num_proposals']}; run `viola-rl propose` on it or lower num_proposals"
            )
        return PolicyConfig(**kwargs)

    def _bind_parts(self) -> None:
        self.encoder = None
        if self.config.policy in ("viola", "patch"):
            self.encoder = find_module(self.policy, ObjectCentricEncoder)
        self.head = find_module(self.policy, GMMHead)
        self.rnn = find_module(self.policy, BCRNNNet) if self.config.policy == "bc_rnn" else None
        self.bc_net = find_module(self.policy, ImageProprioNet) if self.config.policy == "bc" else None

    def _training_names(self) -> list[str]:
        names = self.info["names"]
        return names[: self.config.num_demos] if self.config.num_demos else names

    def _set_proprio_stats(self) -> None:
        """Fill every :class:`ProprioNorm` of the policy from the training demos (saved with the weights)."""
        from viola_rl.data.hdf5 import obs_stats

        stats = obs_stats(self.dataset, PROPRIO_KEYS, self._training_names())
        (jm, js), (gm, gs) = (stats[k] for k in PROPRIO_KEYS)
        values = {"joint_mean": jm, "joint_std": js, "gripper_mean": gm, "gripper_std": gs}
        for module in self.policy.modules():
            if isinstance(module, ProprioNorm):
                module.set_stats({k: torch.from_numpy(v) for k, v in values.items()})

    @property
    def uses_proposals(self) -> bool:
        return self.encoder is not None and self.encoder.uses_proposals

    # ------------------------------------------------------------------ training
    @property
    def window_length(self) -> int:
        """Steps per training window: T (``history``), or the BC-RNN's ``rnn_horizon`` (its acting chunks)."""
        if self.config.policy == "bc_rnn":
            return int(self.policy_config.rnn_horizon)
        return int(self.config.history)

    def _sequence_data(self, names: Sequence[str]):
        from viola_rl.data.sampler import SequenceDataset

        keys = [*IMAGE_KEYS, *PROPRIO_KEYS] + (["proposals"] if self.uses_proposals else [])
        # seed=None: the sampler draws from torch's global RNG, which the trainer checkpoints and restores
        return SequenceDataset(
            self.dataset,
            keys,
            split=list(names),
            seq_len=self.window_length,
            batch_size=self.config.batch_size,
        )

    def _training_data(self):
        if self.dataset is None:
            raise ValueError("VIOLA.learn() needs a dataset: VIOLA(task, dataset='path/to/demos.hdf5')")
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
        from viola_rl.data.augment import make_augmentation
        from viola_rl.objectives import ViolaBCLoss

        data = self._training_data()
        heldout = self._heldout_data()
        k = self.policy_config.num_proposals

        def top_k(td: TensorDictBase) -> TensorDictBase:
            if "proposals" in td.keys():
                td.set("proposals", td.get("proposals")[..., :k, :].contiguous())  # top-K by score
            return td

        def sample() -> TensorDictBase:
            return top_k(data.sample())

        erase = self.policy_config.random_erasing
        augment = make_augmentation(
            shift=self.config.crop_pad, random_erasing=erase, image_size=self.config.image_size
        )
        augment.train()
        run_dir = self.log_dir / self.exp_name
        logger = make_logger(self.logger_kind, self.log_dir, self.exp_name)
        return Trainer(
            self.policy,
            ViolaBCLoss(self.policy),
            sample,
            self.config,
            steps_per_epoch=max(1, len(data) // self.config.batch_size),
            augment=augment,
            logger=logger,
            checkpoint_dir=run_dir / "checkpoints",
            extra={"policy_config": self._policy_config_dict(), "task": self.task},
            heldout_sample=None if heldout is None else (lambda: top_k(heldout.sample())),
        )

    def learn(
        self,
        total_steps: int | None = None,
        epochs: float | None = None,
        callback: Callable | None = None,
        progress_bar: bool = True,
        *,
        resume: bool | str | os.PathLike = False,
    ) -> VIOLA:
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
        """The module that proposes boxes for observations without ``proposals`` (``agentview_image`` in,
        ``proposals`` out): the one given to the constructor, else the shipped sim RPN, with the weights that
        proposed the training demos (:attr:`proposal_source`; older shipped versions are kept for this, the
        current default when the source is unknown), configured for this
        policy's image size and K (frames below the RPN's training size are upsampled for it, as
        ``viola-rl propose`` does for the training demos). Built once, and shared by whoever acts with this
        policy (:class:`viola_rl.OnlineFinetuner` too)."""
        if self.proposal_module is None:
            from viola_rl.proposals.base import ProposalModule
            from viola_rl.proposals.rpn import pretrained_proposals

            weights = self._proposal_weights()
            rpn = pretrained_proposals(
                self.policy_config.image_size, self.policy_config.num_proposals, weights
            )
            self.proposal_module = ProposalModule(rpn).to(self.device)
        return self.proposal_module

    def _proposal_weights(self) -> Path | None:
        """The sim-RPN weights the training demos were proposed with (shipped versions are kept for that), else
        None (the current shipped weights; with a warning when the demos name another source)."""
        from viola_rl.proposals.rpn import weights_for_source

        return weights_for_source(self.proposal_source)

    def _proposals_for(self, agentview: torch.Tensor) -> torch.Tensor:
        module = self.get_proposal_module()
        out = module(TensorDict({"agentview_image": agentview}, batch_size=agentview.shape[:1]))
        return out.get("proposals") if isinstance(out, TensorDictBase) else out

    def prepare_observation(self, observation: Any) -> TensorDict:
        """Validate and convert an observation (see the module docstring) to a (N,) TensorDict on the device."""
        return _prepare_observation(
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
        single = _is_single(observation)
        td = self.prepare_observation(observation)
        n = td.shape[0]
        st = self._state if state is None else state
        starts = _episode_starts(episode_start, n, self.device)
        if st is None or st.n_envs != n:
            st, starts = PolicyState(), torch.ones(n, dtype=torch.bool, device=self.device)
        _ensure_eval(self.policy)
        if self.rnn is not None:
            emb, st = self._step_rnn(td, st, starts)
        else:
            emb, st = self._step_window(td, st, starts)
        dist = GMM(*self.head(emb))
        action = dist.deterministic_sample if deterministic else dist.sample()
        action = action.clamp(-1.0, 1.0).float().cpu().numpy()
        if state is None:
            self._state = st
        return (action[0] if single else action), st

    def _step_window(self, td: TensorDict, st: PolicyState, starts: torch.Tensor):
        if self.encoder is None:  # BC: the current frame only
            emb = self.bc_net(*[td.get(k) for k in (*IMAGE_KEYS, *PROPRIO_KEYS)])
            return emb, PolicyState(length=torch.ones(td.shape[0], dtype=torch.long, device=self.device))
        t = self.config.history
        tokens = self.encoder.encode_frames(td)  # (N, N_tok, D): only the new frame runs the CNNs
        if st.tokens is None:
            window = tokens[:, None].expand(-1, t, -1, -1).clone()
            length = torch.zeros(td.shape[0], dtype=torch.long, device=self.device)
        else:
            window = torch.cat([st.tokens[:, 1:], tokens[:, None]], dim=1)
            length = st.length.clone()
        # a new episode: pad the window with its first frame (as training windows are), masked out
        window[starts] = tokens[starts, None].expand(-1, t, -1, -1)
        length[starts] = 0
        length = (length + 1).clamp_max(t)
        mask = torch.arange(t, device=self.device)[None, :] >= (t - length[:, None])
        emb = self.encoder.aggregate(window, mask)
        return emb, PolicyState(tokens=window, length=length)

    def _step_rnn(self, td: TensorDict, st: PolicyState, starts: torch.Tensor):
        n = td.shape[0]
        count = torch.zeros(n, dtype=torch.long, device=self.device) if st.count is None else st.count.clone()
        count[starts] = 0
        rnn = st.rnn
        reset = (count % self.policy_config.rnn_horizon == 0) | starts
        if rnn is not None and reset.any():
            keep = (~reset).to(rnn[0].dtype)[None, :, None]
            rnn = (rnn[0] * keep, rnn[1] * keep)
        obs = [td.get(k) for k in (*IMAGE_KEYS, *PROPRIO_KEYS)]
        emb, rnn = self.rnn.step(*obs, state=rnn)
        return emb, PolicyState(rnn=rnn, count=count + 1)

    @torch.no_grad()
    def action_distribution(self, window: TensorDictBase) -> GMM:
        """The policy's GMM over a (B, T) window in eval mode (every step), as training computes it."""
        _ensure_eval(self.policy)
        td = window.to(self.device).clone()
        return self.policy.get_dist(td)

    # ------------------------------------------------------------------ persistence
    def _policy_config_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self.policy_config)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def save(self, path: str | os.PathLike) -> Path:
        """Write weights + configs to one file (plain tensors/dicts; ``torch.load(weights_only=True)``)."""
        payload = {
            "format": FORMAT,
            "policy": {k: v.detach().cpu() for k, v in self.policy.state_dict().items()},
            "policy_config": self._policy_config_dict(),
            "train_config": self.config.to_dict(),
            "task": self.task,
            "dataset": None if self.dataset is None else str(self.dataset),
            "proposal_source": self.proposal_source,
            "render_quality": self.render_quality,
            # policy_config's cnn_autocast follows cnn_autocast_for (None = decided from the hardware at run time)
            "cnn_autocast_at_runtime": True,
            "best": None
            if self.trainer is None
            else {"step": self.trainer.best_step, "loss": self.trainer.best_loss},
        }
        return atomic_save(payload, path)

    @classmethod
    def load(
        cls, path: str | os.PathLike, env: Any = None, *, device: str | None = None, **kwargs: Any
    ) -> VIOLA:
        """Rebuild an agent saved with :meth:`save` (``env`` for evaluation; ``device`` overrides).

        ``kwargs`` override saved settings, e.g. ``precision="fp32"`` or ``cnn_autocast=False`` to act in fp32
        whatever the hardware. The CNN trunks' precision is not taken from the file unless it was set there
        on purpose (:func:`saved_policy_config`): by default the machine that loads the policy decides."""
        data = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ValueError(f"{path} is not a VIOLA.save() file (format {FORMAT!r})")
        train = dict(data["train_config"])
        if device is not None:
            train["device"] = device
        agent = cls(
            env if env is not None else data.get("task"),
            None,
            TrainConfig.from_dict(train),
            **{**saved_policy_config(data), **kwargs},
        )
        agent.policy.load_state_dict(data["policy"])
        agent.dataset = None if data.get("dataset") is None else Path(data["dataset"])
        agent.proposal_source = saved_proposal_source(data)
        agent.render_quality = saved_render_quality(data)
        return agent

    def load_weights(self, path: str | os.PathLike) -> dict[str, Any]:
        """Put the policy weights of ``path`` into this agent: a trainer snapshot (``checkpoints/step_<N>.pt``),
        ``best.pt``, ``last.pt`` or a :meth:`save` file of the same architecture. Returns the file's
        ``{"step", "loss"}`` (None where it has none), e.g. to save the model of a chosen training step::

            agent = VIOLA.load("model.pt")
            agent.load_weights("runs/sorting_viola/checkpoints/step_002000.pt")
            agent.save("model_step2000.pt")
        """
        data = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(data, dict) or not isinstance(data.get("policy"), Mapping):
            raise ValueError(f"{path} holds no policy weights (expected a VIOLA.save or Trainer checkpoint)")
        saved = data.get("policy_config") or (data.get("extra") or {}).get("policy_config")
        if saved is not None:
            mine = self._policy_config_dict()
            differ = sorted(
                k for k in set(saved) | set(mine)
                if k != "cnn_autocast" and saved.get(k) != mine.get(k)
            )  # fmt: skip
            if differ:
                raise ValueError(
                    f"{path} was trained with another policy config ({', '.join(differ)} differ); "
                    "load it with the model file of its own run"
                )
        self.policy.load_state_dict(data["policy"])
        self.reset()
        return {"step": data.get("step"), "loss": data.get("loss")}

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, n_eval_episodes: int | None = None, variant: str = "canonical", **kwargs: Any):
        """:func:`viola_rl.evaluation.evaluate_policy` on this agent's env (or a fresh one of its task)."""
        from viola_rl.evaluation.rollout import evaluate_policy

        env = self.env
        if env is None:
            import viola_envs

            env = viola_envs.make_task(
                self.task,
                variant=variant,
                image_size=self.policy_config.image_size,
                render_quality=self.render_quality or "fast",
            )
            self.env = env
        n = self.config.eval_episodes if n_eval_episodes is None else n_eval_episodes
        kwargs.setdefault("horizon", self.config.eval_horizon)
        return evaluate_policy(self, env, n, **kwargs)


# ---------------------------------------------------------------------------- observation handling
def _is_single(observation: Any) -> bool:
    img = observation.get("agentview_image") if hasattr(observation, "get") else None
    if isinstance(observation, TensorDictBase):
        return observation.batch_dims == 0
    return img is not None and np.ndim(img) == 3


def _episode_starts(episode_start: Any, n: int, device: torch.device) -> torch.Tensor:
    if episode_start is None:
        return torch.zeros(n, dtype=torch.bool, device=device)
    starts = torch.as_tensor(np.asarray(episode_start, dtype=bool).reshape(-1), device=device)
    if starts.numel() == 1:
        starts = starts.expand(n).clone()
    if starts.shape != (n,):
        raise ValueError(
            f"episode_start must be a bool or ({n},) bools for {n} environments, got {tuple(starts.shape)}"
        )
    return starts


def _as_tensor(value: Any, key: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value.detach()
    try:
        return torch.from_numpy(np.ascontiguousarray(np.asarray(value)))
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"observation[{key!r}] must be a numpy array or torch tensor, got {type(value)}"
        ) from e


def _image(value: Any, key: str, size: int) -> torch.Tensor:
    x = _as_tensor(value, key)
    expected = f"(3, {size}, {size}) or ({size}, {size}, 3) uint8, optionally with a leading env dimension"
    if x.dtype != torch.uint8:
        raise TypeError(f"observation[{key!r}] must be uint8 images {expected}; got dtype {x.dtype}")
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4:
        raise ValueError(f"observation[{key!r}] must be {expected}; got shape {tuple(x.shape)}")
    if x.shape[1:] == (3, size, size):
        return x
    if x.shape[1:] == (size, size, 3):
        return x.permute(0, 3, 1, 2).contiguous()
    raise ValueError(f"observation[{key!r}] must be {expected}; got shape {tuple(x.shape)}")


def _vector(value: Any, key: str, dim: int) -> torch.Tensor:
    x = _as_tensor(value, key).float()
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[-1] != dim:
        raise ValueError(f"observation[{key!r}] must have shape ({dim},) or (N, {dim}); got {tuple(x.shape)}")
    return x


def _ensure_eval(module: torch.nn.Module) -> None:
    """``module.eval()`` unless every submodule is in eval mode already. Acting calls this every step: the
    check costs about 0.1 ms on the cpu-size VIOLA (157 modules), ``eval()`` itself 0.5 ms, and the batched
    batched step (2 envs, 2 threads, cpu size) measured 3 ms faster without the call: 22.6 vs 25.6 ms median
    over 6 alternating rounds of 100 calls, outside the evaluation loop, on 2026-12-16."""
    if any(m.training for m in module.modules()):
        module.eval()


def _prepare_observation(
    observation: Any,
    config: PolicyConfig,
    *,
    needs_proposals: bool,
    device: torch.device,
    propose: Callable[[torch.Tensor], torch.Tensor],
) -> TensorDict:
    if not (isinstance(observation, (Mapping, TensorDictBase))):
        raise TypeError(
            f"observation must be a dict or TensorDict of arrays, got {type(observation).__name__}"
        )
    keys = set(observation.keys())
    missing = [k for k in (*IMAGE_KEYS, *PROPRIO_KEYS) if k not in keys]
    if missing:
        raise KeyError(
            f"observation is missing {missing}; expected images {IMAGE_KEYS} and proprio {PROPRIO_KEYS} "
            f"(+ optional 'proposals'); got keys {sorted(map(str, keys))}"
        )
    s = config.image_size
    out = {k: _image(observation[k], k, s) for k in IMAGE_KEYS}
    out[PROPRIO_KEYS[0]] = _vector(observation[PROPRIO_KEYS[0]], PROPRIO_KEYS[0], config.joint_dim)
    out[PROPRIO_KEYS[1]] = _vector(observation[PROPRIO_KEYS[1]], PROPRIO_KEYS[1], config.gripper_dim)
    n = out[IMAGE_KEYS[0]].shape[0]
    bad = {k: v.shape[0] for k, v in out.items() if v.shape[0] != n}
    if bad:
        raise ValueError(f"observation entries disagree on the number of environments ({n} images): {bad}")
    out = {k: v.to(device) for k, v in out.items()}
    if needs_proposals:
        k = config.num_proposals
        if "proposals" in keys:
            p = _as_tensor(observation["proposals"], "proposals").float()
            p = p[None] if p.ndim == 2 else p
            if p.shape != (n, k, 4):
                raise ValueError(
                    f"observation['proposals'] must be ({k}, 4) or ({n}, {k}, 4) XYXY pixel boxes "
                    f"(K = num_proposals = {k}); got {tuple(p.shape)}"
                )
            out["proposals"] = p.to(device)
        else:
            out["proposals"] = propose(out[IMAGE_KEYS[0]]).float().to(device)
    return TensorDict(out, batch_size=[n], device=device)
