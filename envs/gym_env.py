"""Gymnasium interface to the VIOLA tasks.

::

    import gymnasium
    import viola_envs.gym_env

    viola_envs.gym_env.register_envs()
    env = gymnasium.make("viola_envs/Sorting-v0", variant="placement", image_size=84)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Observations are a ``Dict`` of the camera images (``(H, W, 3)`` uint8, upright), the proprioceptive
vectors (float32) and, when requested, ``gt_boxes`` (``(N, 4)`` float32 XYXY pixels of the agentview image)
with ``gt_boxes_valid`` (``(N,)`` int8 0/1). ``terminated`` means success, ``truncated`` the task's horizon
(or a simulation failure); ``info`` carries ``success``, ``sim_failure``, ``step`` and ``subgoals``
({sub-goal: reached so far in the episode}, the task's ``SUBGOALS``).

The horizon depends on the variant (see ``TaskEnv.horizon``), so the ids are registered without
``max_episode_steps`` (no ``TimeLimit`` wrapper that would count steps a second time); the env truncates
by itself. Pass ``horizon=`` to change it.

``reset(options={"initial_state": state, "episode_index": i})`` restores a stored evaluation scene
(see :mod:`viola_envs.initial_states`); ``episode_index`` selects the camera pose in ``camera_jitter``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from viola_envs.core import IMAGE_KEYS, PROPRIO_KEYS, TaskEnv, make_task

logger = logging.getLogger(__name__)

__all__ = ["ENV_IDS", "ViolaGymEnv", "register_envs"]

DEFAULT_PROPRIO_KEYS: tuple[str, ...] = PROPRIO_KEYS[:4]
ENV_IDS: dict[str, str] = {
    "sorting": "viola_envs/Sorting-v0",
    "stacking": "viola_envs/Stacking-v0",
    "kitchen": "viola_envs/Kitchen-v0",
}


class ViolaGymEnv(gymnasium.Env):
    """A :class:`gymnasium.Env` over one :class:`viola_envs.core.TaskEnv` (see the module docstring).

    Args:
        task: one of ``viola_envs.core.TASKS``.
        variant: one of ``viola_envs.core.VARIANTS``.
        image_size: side of the square camera images.
        controller: ``"OSC_POSITION"`` (4-D action) or ``"OSC_POSE"`` (7-D).
        camera_obs: include the two camera images in the observation.
        proprio_keys: proprioceptive observations to include (float32).
        gt_boxes: include the ground-truth object boxes of the agentview image.
        object_obs: include the privileged ``object`` state vector (float32).
        render_mode: ``None`` or ``"rgb_array"`` (the agentview image).
        **task_kwargs: further arguments of :func:`viola_envs.core.make_task` (e.g. ``horizon``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task: str = "sorting",
        variant: str = "canonical",
        *,
        image_size: int = 128,
        controller: str = "OSC_POSITION",
        camera_obs: bool = True,
        proprio_keys: Sequence[str] = DEFAULT_PROPRIO_KEYS,
        gt_boxes: bool = False,
        object_obs: bool = False,
        render_mode: str | None = None,
        **task_kwargs: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self._task: TaskEnv = make_task(
            task,
            variant=variant,
            controller=controller,
            image_size=image_size,
            camera_obs=camera_obs,
            gt_boxes=gt_boxes,
            **task_kwargs,
        )
        self.proprio_keys = tuple(proprio_keys)
        self.object_obs = bool(object_obs)
        self._last_obs: dict[str, Any] | None = None
        obs = self._task.reset(seed=0)
        self.observation_space = self._make_observation_space(obs)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self._task.action_dim,), dtype=np.float32)

    # ------------------------------------------------------------------ helpers
    @property
    def task_env(self) -> TaskEnv:
        """The wrapped :class:`~viola_envs.core.TaskEnv`."""
        return self._task

    @property
    def horizon(self) -> int:
        """Steps after which the env truncates an episode."""
        return int(self._task.horizon)

    def _vector_keys(self) -> tuple[str, ...]:
        return self.proprio_keys + (("object",) if self.object_obs else ())

    def _make_observation_space(self, obs: dict[str, np.ndarray]) -> spaces.Dict:
        missing = [k for k in self._vector_keys() if k not in obs]
        if missing:
            raise KeyError(f"observation keys {missing} not provided by the task; available: {sorted(obs)}")
        space: dict[str, spaces.Space] = {}
        for key in IMAGE_KEYS:
            if key in obs:
                space[key] = spaces.Box(0, 255, shape=obs[key].shape, dtype=np.uint8)
        for key in self._vector_keys():
            space[key] = spaces.Box(-np.inf, np.inf, shape=np.shape(obs[key]), dtype=np.float32)
        if "gt_boxes" in obs:
            space["gt_boxes"] = spaces.Box(-np.inf, np.inf, shape=obs["gt_boxes"].shape, dtype=np.float32)
            space["gt_boxes_valid"] = spaces.MultiBinary(obs["gt_boxes_valid"].shape[0])
        return spaces.Dict(space)

    def _read_obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Fresh arrays (never views of the simulator's buffers) in the space's dtypes."""
        self._last_obs = obs
        out: dict[str, np.ndarray] = {}
        for key, space in self.observation_space.spaces.items():
            out[key] = np.array(obs[key], dtype=space.dtype, copy=True)
        return out

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Resets to a random scene drawn from ``self.np_random`` (seeded by ``seed``), or to
        ``options["initial_state"]``; ``options["episode_index"]`` sets the camera-jitter pose."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"initial_state", "episode_index"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; valid: 'initial_state', 'episode_index'"
            )
        kwargs: dict[str, Any] = {}
        if options.get("episode_index") is not None:
            kwargs["episode_index"] = int(options["episode_index"])
        state = options.get("initial_state")
        if state is not None:
            obs = self._task.reset(initial_state=np.asarray(state, dtype=np.float64), **kwargs)
        else:
            obs = self._task.reset(seed=int(self.np_random.integers(2**31 - 1)), **kwargs)
        return self._read_obs(obs), {
            "success": False, "sim_failure": False, "step": 0, "subgoals": self._task.subgoals_reached(),
        }  # fmt: skip

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self._task.step(action)  # checked and cast there
        info = {
            "success": bool(info.get("success", terminated)),
            "sim_failure": bool(info.get("sim_failure", False)),
            "step": int(info.get("step", 0)),
            "subgoals": self._task.subgoals_reached(),
        }
        return self._read_obs(obs), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        """The agentview image (H, W, 3) uint8 at the current state when ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            logger.warning("ViolaGymEnv.render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self._last_obs is not None and "agentview_image" in self._last_obs:
            return np.array(self._last_obs["agentview_image"], dtype=np.uint8, copy=True)
        return np.array(self._task.render_obs()["agentview_image"], dtype=np.uint8, copy=True)

    def get_state(self) -> np.ndarray:
        """Flat MuJoCo state (float64), as stored by :mod:`viola_envs.initial_states`."""
        return self._task.get_state()

    def close(self) -> None:
        task = self.__dict__.get("_task")
        if task is not None:
            task.close()
        self.__dict__["_task"] = None


def register_envs() -> list[str]:
    """Registers ``viola_envs/Sorting-v0``, ``viola_envs/Stacking-v0`` and ``viola_envs/Kitchen-v0``
    (idempotent) and returns their ids. Keyword arguments of :class:`ViolaGymEnv` can be passed to
    :func:`gymnasium.make`."""
    for task, env_id in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="viola_envs.gym_env:ViolaGymEnv",
            max_episode_steps=None,
            kwargs={"task": task},
        )
    return list(ENV_IDS.values())
