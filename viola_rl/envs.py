"""TorchRL environment over the VIOLA robosuite tasks (``viola_envs``).

:class:`ViolaEnv` wraps one :class:`viola_envs.core.TaskEnv` as a :class:`torchrl.envs.EnvBase` with an
empty batch size. :func:`make_env` is the entry point::

    from viola_rl.envs import make_env
    env = make_env("sorting", variant="canonical", image_size=128, seed=0)
    rollout = env.rollout(10)          # random actions

Keys (all with the env's empty batch size):

- images ``agentview_image`` / ``robot0_eye_in_hand_image``: ``(3, H, W)`` uint8 (only when ``camera_obs``);
- proprioception, one key per entry of ``proprio_keys``: float32 vectors;
- ``gt_boxes`` ``(N, 4)`` float32 XYXY pixels and ``gt_boxes_valid`` ``(N,)`` bool (only when ``gt_boxes``);
- ``object`` float32 privileged object state (only when ``object_obs``);
- ``success`` and ``sim_failure`` ``(1,)`` bool (observations, not done keys);
- ``subgoals`` ``(len(task_env.subgoal_names),)`` bool, only with ``subgoals=True``: which of the task's
  sub-goals the episode has reached so far (``viola_envs`` ``SUBGOALS``; evaluation records them);
- ``action`` float32 bounded in ``[-1, 1]``; ``reward`` ``(1,)`` float32;
- ``done`` / ``terminated`` (success) / ``truncated`` (horizon or simulation failure) ``(1,)`` bool.

Fixed evaluation scenes. ``reset`` reads two optional entries of its input tensordict:
``initial_state`` (flat float64 MuJoCo state as stored by :mod:`viola_envs.initial_states`) and
``episode_index`` (int, selects the camera pose in the ``camera_jitter`` variant)::

    td = TensorDict({"initial_state": torch.from_numpy(s), "episode_index": torch.tensor(7)}, [])
    td = env.reset(td)

Alternatively pass ``initial_states=viola_envs.initial_states.load(task, variant).run(0)`` (or any
``(N, S)`` array, optionally with ``episode_index``) at construction: every reset that is not given an
explicit ``initial_state`` then takes the next state of that sequence, in order, wrapping around after the
last one (with a log message). This is the way to use fixed scenes under collectors and
:class:`~torchrl.envs.ParallelEnv`, which do not forward extra reset entries to the workers.
``env.reset(td, set_state=True)`` is also accepted and then requires ``initial_state``.

Seeding: :meth:`set_seed` seeds a numpy generator from which every random reset draws the seed of the
task's scene sampler, so a seeded env replays the same sequence of scenes. :meth:`reset_state` /
:meth:`repeat_reset` make the next reset begin the last episode again, with the same scenes after it (how
:mod:`viola_rl.agents.online.resume` puts a checkpointed episode in flight back).

Headless rendering: importing :mod:`viola_envs` sets ``MUJOCO_GL=egl`` unless the variable is already set,
which renders with Mesa (llvmpipe) on machines without a display or GPU. Set ``MUJOCO_GL`` yourself
(``egl`` or ``osmesa``) before the first import of mujoco/robosuite if you need another backend.
Rendering dominates the step time on CPU: use ``camera_obs=False`` where images are not needed.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from viola_envs.core import IMAGE_KEYS, TaskEnv, make_task
from viola_envs.core import PROPRIO_KEYS as TASK_PROPRIO_KEYS
from viola_envs.initial_states import as_initial_states
from viola_envs.meshes import check_render_quality  # the check lives with the render qualities
from viola_rl.keys import PROPOSALS, ObsKeys
from viola_rl.proposals.transform import ProposalTransform  # noqa: F401  (the env's transform, one home)

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_PROPRIO_KEYS",
    "IMAGE_KEYS",
    "ProposalTransform",
    "ViolaEnv",
    "as_initial_states",
    "check_render_quality",
    "make_env",
    "make_env_from_args",
]

#: the proprioception the TorchRL env delivers unless told otherwise (the policies read the first two)
DEFAULT_PROPRIO_KEYS: tuple[str, ...] = TASK_PROPRIO_KEYS[:4]


class ViolaEnv(EnvBase):
    """TorchRL env over one :class:`viola_envs.core.TaskEnv` (see the module docstring for keys,
    fixed initial states, seeding and headless rendering).

    Args:
        task_env: the framework-free task environment to wrap (the wrapper owns and closes it).

    Keyword Args:
        proprio_keys: proprioceptive observation keys to expose (cast to float32).
        object_obs: also expose the privileged ``object`` state vector.
        device: device of the output tensors.
        seed: seed of the scene sampler (see :meth:`set_seed`); random if ``None``.
        initial_states: fixed scenes that resets walk through in order (see the module docstring).
        warmup_steps: after every reset, step the task this many times with zero motion and the gripper
            open before returning the first observation (the paper's evaluation protocol: the scene settles
            and the gripper opens). They count toward the task's horizon (:func:`make_env` adds them to
            ``horizon``), never reach the policy and give no reward.
        subgoals: also deliver the ``subgoals`` key (see the module docstring). Off by default, so stored
            roll-outs and replay buffers keep their keys.
    """

    batch_locked = True
    _supports_set_state = True

    def __init__(
        self,
        task_env: TaskEnv,
        *,
        proprio_keys: Sequence[str] = DEFAULT_PROPRIO_KEYS,
        object_obs: bool = False,
        device: torch.device | str = "cpu",
        seed: int | None = None,
        initial_states: Any = None,
        warmup_steps: int = 0,
        obs_keys: ObsKeys | None = None,
        image_size: int | None = None,
        proposal_module: torch.nn.Module | None = None,
        proposal_image_size: int | None = None,
        subgoals: bool = False,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        if obs_keys is not None and image_size is None:
            raise ValueError("ViolaEnv(obs_keys=...) needs image_size, the policy's frame size")
        if proposal_module is not None and obs_keys is None:
            raise ValueError(
                "ViolaEnv(proposal_module=...) proposes on a foreign env's frames before they are resized and "
                "needs obs_keys; for the project's tasks add viola_rl.envs.ProposalTransform instead"
            )
        self.obs_keys, self.image_size = obs_keys, image_size
        self.proposal_module = None if proposal_module is None else proposal_module.eval()
        self.proposal_image_size = None if proposal_image_size is None else int(proposal_image_size)
        if int(warmup_steps) < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps!r}")
        self.warmup_steps = int(warmup_steps)
        self._task = task_env
        names = tuple(getattr(task_env, "subgoal_names", ()))
        if subgoals and not names:
            raise ValueError(
                f"ViolaEnv(subgoals=True): {type(task_env).__name__} names no sub-goals (subgoal_names); "
                "leave subgoals off for it"
            )
        self.subgoal_names: tuple[str, ...] = names if subgoals else ()
        self.proprio_keys = tuple(proprio_keys)
        self.object_obs = bool(object_obs)
        self._fixed = as_initial_states(initial_states)
        self._cursor = 0
        self._rng = np.random.default_rng(seed)
        self._last_reset: dict[str, Any] | None = None  # see reset_state
        self._make_specs(self._task.reset(seed=int(self._rng.integers(2**31 - 1))))
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ properties
    @property
    def task_env(self) -> TaskEnv:
        """The wrapped :class:`~viola_envs.core.TaskEnv` (for privileged access, e.g. experts)."""
        return self._task

    @property
    def horizon(self) -> int:
        return int(self._task.horizon)

    @property
    def image_keys(self) -> tuple[str, ...]:
        return tuple(k for k in IMAGE_KEYS if k in self.observation_spec.keys())

    def _mapped(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """A foreign env's observation as the policy's inputs (``obs_keys``), at ``image_size``."""
        from viola_rl.data.inputs import policy_inputs

        missing = [k for k in self.obs_keys.file_keys() if k not in obs]
        if missing:
            raise KeyError(
                f"env {self._task.task!r} has no observation {missing} that obs_keys={self.obs_keys} names; "
                f"it has {sorted(obs)}"
            )
        arrays = {k: torch.from_numpy(np.ascontiguousarray(obs[k])) for k in self.obs_keys.file_keys()}
        if self.proposal_module is not None:
            arrays[PROPOSALS] = self._propose(arrays[self.obs_keys.workspace])
        return policy_inputs(arrays, self.obs_keys, int(self.image_size))

    def _propose(self, frame: torch.Tensor) -> torch.Tensor:
        """(K, 4) boxes of the env's own (H, W, 3) workspace frame, before it is resized to the policy's size
        (:func:`~viola_rl.proposals.transform.propose_frame`; :class:`ProposalTransform` does not fit here: it
        runs on the env's output, which is already resized)."""
        from viola_rl.proposals.transform import propose_frame

        where = f"env {self._task.task!r}'s {self.obs_keys.workspace!r}"
        return propose_frame(self.proposal_module, frame, self.proposal_image_size, where)

    # ------------------------------------------------------------------ specs
    def _make_specs(self, obs: dict[str, np.ndarray]) -> None:
        if self.obs_keys is not None:
            self._make_mapped_specs(self._mapped(obs))
            return
        missing = [k for k in self.proprio_keys if k not in obs]
        if missing:
            raise KeyError(
                f"proprio_keys {missing} are not observations of task {self._task.task!r}; "
                f"available: {sorted(obs)}"
            )
        spec: dict[str, Any] = {}
        for key in IMAGE_KEYS:
            if key in obs:
                h, w, c = obs[key].shape
                spec[key] = Bounded(0, 255, shape=(c, h, w), dtype=torch.uint8, device=self.device)
        for key in self.proprio_keys + (("object",) if self.object_obs else ()):
            spec[key] = Unbounded(shape=obs[key].shape, dtype=torch.float32, device=self.device)
        if "gt_boxes" in obs:
            spec["gt_boxes"] = Unbounded(shape=obs["gt_boxes"].shape, dtype=torch.float32, device=self.device)
            spec["gt_boxes_valid"] = Categorical(
                2, shape=obs["gt_boxes_valid"].shape, dtype=torch.bool, device=self.device
            )
        self._finish_specs(spec)

    def _make_mapped_specs(self, mapped: dict[str, torch.Tensor]) -> None:
        spec: dict[str, Any] = {}
        for key, value in mapped.items():
            if value.dtype == torch.uint8:
                spec[key] = Bounded(0, 255, shape=value.shape, dtype=torch.uint8, device=self.device)
            else:
                spec[key] = Unbounded(shape=value.shape, dtype=torch.float32, device=self.device)
        self._finish_specs(spec)

    def _finish_specs(self, spec: dict[str, Any]) -> None:
        for key in ("success", "sim_failure"):
            spec[key] = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
        if self.subgoal_names:
            spec["subgoals"] = Categorical(
                2, shape=(len(self.subgoal_names),), dtype=torch.bool, device=self.device
            )
        self.observation_spec = Composite(spec, shape=())
        self.action_spec = Bounded(
            -1.0, 1.0, shape=(self._task.action_dim,), dtype=torch.float32, device=self.device
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {
                key: Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
                for key in ("done", "terminated", "truncated")
            },
            shape=(),
        )

    # ------------------------------------------------------------------ conversions
    def map_observation(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """A raw observation of the wrapped task as this env delivers it (the policy's keys and sizes)."""
        return self._read_obs(obs)

    def _read_obs(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        if self.obs_keys is not None:
            return self._mapped(obs)
        out: dict[str, torch.Tensor] = {}
        for key in self.image_keys:
            out[key] = torch.from_numpy(np.ascontiguousarray(obs[key].transpose(2, 0, 1)))
        for key in self.proprio_keys + (("object",) if self.object_obs else ()):
            out[key] = torch.from_numpy(np.asarray(obs[key], dtype=np.float32))
        if "gt_boxes" in self.observation_spec.keys():
            out["gt_boxes"] = torch.from_numpy(np.asarray(obs["gt_boxes"], dtype=np.float32))
            out["gt_boxes_valid"] = torch.from_numpy(np.asarray(obs["gt_boxes_valid"], dtype=bool))
        return out

    @staticmethod
    def _flag(value: Any) -> torch.Tensor:
        return torch.tensor([bool(value)], dtype=torch.bool)

    def _read_reset_request(
        self, tensordict: TensorDictBase | None, set_state: bool
    ) -> tuple[np.ndarray | None, int | None]:
        """The fixed scene to reset to: from the input tensordict, else from the construction-time
        sequence, else ``(None, None)`` (random scene)."""
        state = episode = None
        if tensordict is not None:
            state = tensordict.get("initial_state", None)
            episode = tensordict.get("episode_index", None)
        if set_state and state is None:
            raise ValueError("reset(set_state=True) needs an 'initial_state' entry in the input tensordict.")
        if state is not None:
            state = state.detach().cpu().numpy().astype(np.float64).reshape(-1)
            return state, None if episode is None else int(episode.reshape(-1)[0].item())
        if self._fixed is None:
            return None, None if episode is None else int(episode.reshape(-1)[0].item())
        states, indices = self._fixed
        i = self._cursor % len(states)
        if self._cursor and i == 0:
            logger.info(
                "ViolaEnv: all %d fixed initial states used; starting again from the first", len(states)
            )
        self._cursor += 1
        return states[i], (int(indices[i]) if indices is not None else i)

    # ------------------------------------------------------------------ EnvBase API
    def reset_state(self) -> dict[str, Any]:
        """What the last reset started from: ``{"rng": the scene generator's state as JSON, "cursor": the
        fixed-scene cursor}``, both as they were before it; :meth:`repeat_reset` takes it back."""
        if self._last_reset is None:
            raise RuntimeError(
                "ViolaEnv.reset_state(): this env was never reset, or its last reset was given an explicit "
                "initial_state, which reset_state does not keep; reset it without one first"
            )
        return dict(self._last_reset)

    def repeat_reset(self, state: dict[str, Any]) -> None:
        """Make the next reset without an explicit ``initial_state`` begin the episode that started from
        ``state`` (a :meth:`reset_state`), with the same scene generator after it."""
        self._rng.bit_generator.state = json.loads(state["rng"])
        self._cursor = int(state["cursor"])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        before = {"rng": json.dumps(self._rng.bit_generator.state), "cursor": self._cursor}
        explicit = tensordict is not None and tensordict.get("initial_state", None) is not None
        state, episode = self._read_reset_request(tensordict, bool(kwargs.get("set_state", False)))
        self._last_reset = None if explicit else before
        reset_kwargs: dict[str, Any] = {}
        if episode is not None:
            reset_kwargs["episode_index"] = episode
        if state is not None:
            obs = self._task.reset(initial_state=state, **reset_kwargs)
        else:
            obs = self._task.reset(seed=int(self._rng.integers(2**31 - 1)), **reset_kwargs)
        if self.warmup_steps:
            still = np.zeros(self._task.action_dim)
            still[-1] = -1.0  # gripper open
            for _ in range(self.warmup_steps):
                obs = self._task.step(still)[0]
        out = self._read_obs(obs)
        false = self._flag(False)
        for key in ("success", "sim_failure", "done", "terminated", "truncated"):
            out[key] = false.clone()
        if self.subgoal_names:
            out["subgoals"] = torch.tensor(list(self._task.subgoals_reached().values()), dtype=torch.bool)
        return TensorDict(out, batch_size=(), device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if not action.dtype.is_floating_point:  # the numpy task would take integers; the spec says float32
            raise TypeError(
                f"action has dtype {action.dtype}; the action_spec is float32 of shape "
                f"({self._task.action_dim},) in [-1, 1]: pass a float tensor (e.g. env.action_spec.rand())"
            )
        action = action.detach().cpu().numpy().astype(np.float64)
        obs, reward, terminated, truncated, info = self._task.step(action)
        out = self._read_obs(obs)
        out["reward"] = torch.tensor([float(reward)], dtype=torch.float32)
        out["terminated"] = self._flag(terminated)
        out["truncated"] = self._flag(truncated)
        out["done"] = self._flag(terminated or truncated)
        out["success"] = self._flag(info.get("success", terminated))
        out["sim_failure"] = self._flag(info.get("sim_failure", False))
        if self.subgoal_names:
            out["subgoals"] = torch.as_tensor(np.asarray(info["subgoals"], dtype=bool))
        return TensorDict(out, batch_size=(), device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        task = self.__dict__.pop("_task", None)  # closing twice must not close robosuite twice
        if task is not None:
            task.close()
        super().close(raise_if_closed=raise_if_closed)


def make_env(
    task: str,
    variant: str = "canonical",
    *,
    image_size: int = 128,
    controller: str = "OSC_POSITION",
    camera_obs: bool = True,
    proprio_keys: Sequence[str] = DEFAULT_PROPRIO_KEYS,
    gt_boxes: bool = False,
    object_obs: bool = False,
    device: torch.device | str = "cpu",
    seed: int | None = None,
    initial_states: Any = None,
    warmup_steps: int = 0,
    subgoals: bool = False,
    **task_kwargs: Any,
) -> ViolaEnv:
    """Builds a :class:`ViolaEnv` for ``task`` (one of ``viola_envs.TASKS``) and ``variant``.

    ``task_kwargs`` (e.g. ``horizon``) go to :func:`viola_envs.core.make_task`; unknown task or variant
    names raise its ``ValueError``. The function and its arguments are picklable, so
    ``functools.partial(make_env, "sorting", image_size=84)`` is a valid ``create_env_fn`` for
    :class:`~torchrl.envs.ParallelEnv` and the multi-process collectors. ``warmup_steps`` (see
    :class:`ViolaEnv`) are added to the horizon, so an episode still has ``horizon`` policy steps.
    ``subgoals``: deliver the ``subgoals`` key (see :class:`ViolaEnv`).
    """
    if warmup_steps:
        from viola_envs.core import _task_class

        base = task_kwargs.get("horizon") or _task_class(task).HORIZONS[variant]
        task_kwargs["horizon"] = int(base) + int(warmup_steps)
    task_env = make_task(
        task,
        variant=variant,
        controller=controller,
        image_size=image_size,
        camera_obs=camera_obs,
        gt_boxes=gt_boxes,
        **task_kwargs,
    )
    return ViolaEnv(
        task_env,
        proprio_keys=proprio_keys,
        object_obs=object_obs,
        device=device,
        seed=seed,
        initial_states=initial_states,
        warmup_steps=warmup_steps,
        subgoals=subgoals,
    )


def make_env_from_args(
    env_args: dict[str, Any],
    *,
    obs_keys: ObsKeys | None = None,
    image_size: int,
    horizon: int | None = None,
    device: torch.device | str = "cpu",
    seed: int | None = None,
    initial_states: Any = None,
    warmup_steps: int = 0,
    proposal_module: torch.nn.Module | None = None,
    proposal_image_size: int | None = None,
    num_proposals: int | None = None,
    **env_kwargs: Any,
) -> EnvBase:
    """The TorchRL env of the simulator a dataset's ``env_args`` (robomimic's ``env_meta``) name.

    One of the project's tasks (``env_kwargs["task"]`` set) is built by :func:`make_env`; any other name is a
    robosuite env (``robosuite.make``, :mod:`viola_envs.foreign`), whose observations are mapped onto the
    policy's inputs by ``obs_keys`` (default: robosuite's names) and resized to ``image_size``. ``horizon``
    counts policy steps; ``warmup_steps`` are added to it. ``env_kwargs`` replace entries of the file's.

    ``proposal_module`` (e.g. ``agent.get_proposal_module()``) adds ``proposals`` to every observation, made
    as the training demos' were: on a foreign env's own workspace frame, before the resize, which must be
    ``proposal_image_size`` px (the policy's :attr:`~viola_rl.VIOLA.proposal_image_size`); for one of the
    project's tasks, on its frames through :class:`ProposalTransform` (``num_proposals`` boxes)."""
    kwargs = dict(env_args.get("env_kwargs") or {})
    if kwargs.get("task") is not None:
        size = int(proposal_image_size or image_size)
        if proposal_module is not None and (num_proposals is None or size != int(image_size)):
            raise ValueError(
                f"task {kwargs['task']!r}: proposals on its frames need num_proposals (K) and the policy's "
                f"image_size ({image_size}) equal to the frames the proposals were made on ({size})"
            )
        env = make_env(
            kwargs["task"], kwargs.get("variant", "canonical"), image_size=image_size,
            controller=kwargs.get("controller", "OSC_POSITION"), proprio_keys=TASK_PROPRIO_KEYS[:2],
            device=device, seed=seed, initial_states=initial_states, warmup_steps=warmup_steps,
            horizon=horizon, render_quality=kwargs.get("render_quality", "fast"),
        )  # fmt: skip
        if proposal_module is None:
            return env
        from torchrl.envs import TransformedEnv

        return TransformedEnv(env, ProposalTransform(proposal_module, int(num_proposals)))
    from viola_envs.foreign import make_robosuite_task

    total = None if horizon is None else int(horizon) + int(warmup_steps)
    task = make_robosuite_task(env_args, horizon=total, **env_kwargs)
    return ViolaEnv(
        task, obs_keys=obs_keys or ObsKeys(), image_size=image_size, device=device, seed=seed,
        initial_states=initial_states, warmup_steps=warmup_steps, proposal_module=proposal_module,
        proposal_image_size=proposal_image_size,
    )  # fmt: skip
