"""Any robosuite environment as a task: the env a robomimic-layout file names, and a scripted Lift expert.

A robomimic dataset names its simulator in ``data.attrs["env_args"]`` (robomimic's ``env_meta``):
``{"env_name": "Lift", "type": 1, "env_kwargs": {"robots": ["Panda"], "controller_configs": {...},
"camera_names": [...], "camera_heights": 84, ...}}``. :func:`make_robosuite_task` builds that env with
robosuite's own ``robosuite.make`` and wraps it in :class:`RobosuiteTask`, which has the interface of
:class:`viola_envs.core.TaskEnv` (``reset(seed=, initial_state=)``, ``step``, ``get_state``, ``reset_to``,
``env_args``, ``action_dim``, ``horizon``, ...), so the TorchRL env (:class:`viola_rl.envs.ViolaEnv`), the
evaluator, the collector and teleoperation drive it as they drive the project's tasks. Observations are
robosuite's own dict, with robosuite's key names (``agentview_image``, ``robot0_eef_pos``, ``cube_pos``, ...).

Seeding: ``reset(seed=s)`` re-seeds robosuite's own generator in place (the object placement sampler and the
robot's initial-joint noise hold that generator), so a seed names one scene.

:class:`LiftExpert` solves robosuite's ``Lift`` with OSC_POSE (7-D delta actions): above the cube, down,
close, lift. It reads the observation's ``cube_pos`` and ``robot0_eef_pos`` (privileged state).
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Mapping
from typing import Any

import numpy as np

from .core import _SIM_ERRORS, check_action, check_flat_state, controller_config, restart_controllers
from .gl_order import load_triton_before_gl

logger = logging.getLogger(__name__)

__all__ = ["LiftExpert", "RobosuiteTask", "check_env_name", "default_env_args", "make_robosuite_task"]

#: robomimic's EnvType.ROBOSUITE_TYPE
ROBOSUITE_TYPE = 1
#: keyword arguments this wrapper decides (the simulation runs offscreen, the horizon is counted here)
_FORCED = {"has_renderer": False, "ignore_done": True, "hard_reset": False}


def robosuite_env_names() -> list[str]:
    """The environment names robosuite registers (``Lift``, ``PickPlaceCan``, ``NutAssemblySquare``, ...)."""
    from robosuite.environments.base import REGISTERED_ENVS

    return sorted(REGISTERED_ENVS)


def check_env_name(name: str, where: str = "env_args") -> None:
    """``ValueError`` naming the valid envs when robosuite has no environment ``name``."""
    names = robosuite_env_names()
    if name not in names:
        raise ValueError(
            f"{where}: robosuite has no environment {name!r}; valid: {', '.join(names)} "
            "(fix env_args['env_name'] in the dataset, or pass the env with --env)"
        )


def default_env_args(
    env_name: str = "Lift",
    *,
    controller: str = "OSC_POSE",
    image_size: int = 84,
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand"),
    control_freq: int = 20,
) -> dict[str, Any]:
    """robomimic-style ``env_args`` of a robosuite env with a Panda, ``controller`` and square cameras."""
    return {
        "env_name": env_name,
        "type": ROBOSUITE_TYPE,
        "env_kwargs": {
            "robots": ["Panda"],
            "controller_configs": controller_config(controller),
            "has_renderer": False,
            "has_offscreen_renderer": True,
            "ignore_done": True,
            "use_object_obs": True,
            "use_camera_obs": True,
            "camera_names": list(cameras),
            "camera_heights": int(image_size),
            "camera_widths": int(image_size),
            "camera_depths": False,
            "reward_shaping": False,
            "control_freq": int(control_freq),
        },
    }


class RobosuiteTask:
    """One robosuite environment with :class:`viola_envs.core.TaskEnv`'s interface (see the module docstring).

    Args:
        env_name: a robosuite environment (``robosuite_env_names()``).
        env_kwargs: ``robosuite.make`` keyword arguments, as a dataset's ``env_args["env_kwargs"]`` stores them.
        horizon: control steps before ``truncated`` (default 500).
        camera_obs: return the camera images (rendering is robosuite's, as the file's ``use_camera_obs`` says).
    """

    variant = "default"
    #: robosuite's meshes as they are (no decimated copies): not one of the project's render qualities
    render_quality = None

    def __init__(
        self,
        env_name: str,
        env_kwargs: Mapping[str, Any] | None = None,
        *,
        horizon: int | None = None,
        camera_obs: bool = True,
    ) -> None:
        import robosuite

        check_env_name(env_name)
        robosuite.macros.IMAGE_CONVENTION = "opencv"
        self.task = env_name
        self._kwargs = copy.deepcopy(dict(env_kwargs or {}))
        kwargs = {**self._kwargs, **_FORCED}
        kwargs.setdefault("robots", ["Panda"])
        if kwargs.get("controller_configs") is None:
            kwargs["controller_configs"] = controller_config("OSC_POSE")
        load_triton_before_gl()
        try:
            self.env = robosuite.make(env_name, **kwargs)
        except TypeError as e:  # an env_kwargs key this robosuite does not know
            raise ValueError(f"robosuite.make({env_name!r}) refused env_args['env_kwargs']: {e}") from e
        self.horizon = int(horizon) if horizon is not None else 500
        self.action_dim = int(self.env.action_dim)
        self.camera_obs = bool(camera_obs)
        self.camera_keys = tuple(f"{c}_image" for c in kwargs.get("camera_names") or ())
        self.controller = _controller_name(kwargs["controller_configs"])
        self._step = 0
        self._done = False
        self._raw: dict[str, np.ndarray] = {}
        self._ever_reset = False

    # ------------------------------------------------------------------ reset / step
    def reset(
        self,
        seed: int | None = None,
        initial_state: np.ndarray | None = None,
        episode_index: int | None = None,
    ) -> dict[str, np.ndarray]:
        """Start an episode: ``seed`` names the scene; ``initial_state`` (a flat state) restores one exactly;
        ``episode_index`` is accepted for the TaskEnv interface and unused."""
        if seed is None:
            seed = int(np.random.default_rng().integers(2**31))
        # in place: the placement sampler and the robot's reset hold this very generator object
        self.env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state
        self.env.reset()
        self._ever_reset = True
        if initial_state is not None:
            return self.reset_to(initial_state)
        return self._begin()

    def reset_to(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Load a flat MuJoCo state (time, qpos, qvel), as robomimic's ``states`` store it."""
        what = f"robosuite env {self.task!r}; the file's states come from another env or robot"
        state = check_flat_state(self.env, state, what)
        if not self._ever_reset:
            self.reset(seed=0)
        self.env.sim.set_state_from_flattened(state)
        self.env.sim.forward()
        restart_controllers(self.env)
        return self._begin()

    def _begin(self) -> dict[str, np.ndarray]:
        self._step, self._done = 0, False
        self._raw = self.env._get_observations(force_update=True)
        return self._obs()

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        """One control step: (obs, reward, terminated = success, truncated = horizon or failure, info)."""
        if self._done:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        a = check_action(action, self.action_dim, self.controller)
        failure = False
        try:
            self._raw = self.env.step(a)[0]
        except _SIM_ERRORS as err:
            logger.warning("%s: simulation failure at step %d: %s", self.task, self._step, err)
            failure = True
        self._step += 1
        success = not failure and bool(self.env._check_success())
        truncated = failure or (self._step >= self.horizon and not success)
        self._done = success or truncated
        info = {"success": success, "sim_failure": failure, "step": self._step}
        return self._obs(), float(success), success, truncated, info

    # ------------------------------------------------------------------ observations
    def _obs(self) -> dict[str, np.ndarray]:
        obs = {k: np.array(v) for k, v in self._raw.items() if self.camera_obs or k not in self.camera_keys}
        return obs

    def render_obs(self) -> dict[str, np.ndarray]:
        """The camera images at the current state."""
        raw = self.env._get_observations(force_update=True)
        return {k: np.array(raw[k]) for k in self.camera_keys if k in raw}

    def set_camera_obs(self, enabled: bool) -> None:
        self.camera_obs = bool(enabled)

    def obs_spec(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """{key: (shape, dtype)} of the observations at the current state."""
        return {k: (v.shape, v.dtype) for k, v in self._obs().items()}

    # ------------------------------------------------------------------ state / meta
    def get_state(self) -> np.ndarray:
        return np.array(self.env.sim.get_state().flatten(), dtype=np.float64)

    def is_success(self) -> bool:
        return bool(self.env._check_success())

    @property
    def step_count(self) -> int:
        return self._step

    def env_args(self) -> dict[str, Any]:
        """robomimic's ``env_meta``: ``make_robosuite_task(env_args())`` rebuilds this env."""
        import robosuite

        return {
            "env_name": self.task,
            "type": ROBOSUITE_TYPE,
            "env_version": robosuite.__version__,
            "env_kwargs": copy.deepcopy(self._kwargs),
        }

    def model_xml(self) -> str:
        return self.env.sim.model.get_xml()

    def close(self) -> None:
        self.env.close()

    def __repr__(self) -> str:
        return f"RobosuiteTask({self.task!r}, controller={self.controller!r})"


def _controller_name(cfg: Mapping[str, Any]) -> str:
    parts = cfg.get("body_parts") or {}
    arm = parts.get("right") or next(iter(parts.values()), {}) if parts else cfg
    return str(arm.get("type", "?"))


def make_robosuite_task(
    env_args: Mapping[str, Any], *, horizon: int | None = None, camera_obs: bool = True, **overrides: Any
) -> RobosuiteTask:
    """The robosuite env a dataset's ``env_args`` name (``overrides`` replace entries of its env_kwargs)."""
    if not isinstance(env_args, Mapping) or "env_name" not in env_args:
        raise ValueError(
            f"env_args must be a dict with 'env_name' (robomimic's env_meta), got {env_args!r}; "
            "set data.attrs['env_args'] in the dataset"
        )
    kwargs = {**dict(env_args.get("env_kwargs") or {}), **overrides}
    return RobosuiteTask(str(env_args["env_name"]), kwargs, horizon=horizon, camera_obs=camera_obs)


class LiftExpert:
    """Scripted solver of robosuite's ``Lift`` with OSC_POSE: above the cube, down, close, lift.

    ``noise``: std of Gaussian noise on the position part of the action (varied demonstrations)."""

    #: OSC_POSE maps a unit position action to this many metres of motion per step
    STEP_M = 0.05
    HOVER_M = 0.06
    LIFT_M = 0.15
    GRASP_STEPS = 8

    def __init__(self, env: RobosuiteTask, noise: float = 0.0, seed: int | None = None) -> None:
        if env.task != "Lift" or env.action_dim != 7:
            raise ValueError(f"LiftExpert drives robosuite's Lift with OSC_POSE (7-D), got {env!r}")
        self.env, self.noise = env, float(noise)
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self.phase, self.count, self.lift_z = "above", 0, None

    def act(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        cube, eef = np.asarray(obs["cube_pos"]), np.asarray(obs["robot0_eef_pos"])
        grip = -1.0
        if self.phase == "above":
            target = cube + [0.0, 0.0, self.HOVER_M]
            if np.linalg.norm((target - eef)[:2]) < 0.01 and abs(target[2] - eef[2]) < 0.02:
                self.phase = "down"
        if self.phase == "down":
            target = cube + [0.0, 0.0, -0.005]
            if abs(eef[2] - target[2]) < 0.01:
                self.phase = "grasp"
        if self.phase == "grasp":
            target, grip = eef.copy(), 1.0
            self.count += 1
            if self.count >= self.GRASP_STEPS:
                self.phase, self.lift_z = "lift", float(cube[2] + self.LIFT_M)
        if self.phase == "lift":
            target, grip = np.array([cube[0], cube[1], self.lift_z]), 1.0
        move = np.clip((target - eef) / self.STEP_M, -1.0, 1.0)
        if self.noise:
            move = np.clip(move + self.rng.normal(0.0, self.noise, 3), -1.0, 1.0)
        return np.concatenate([move, np.zeros(3), [grip]])
