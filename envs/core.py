"""`TaskEnv`: the framework-free (numpy only) task interface of viola_envs, and `make_task`.

See docs/architecture.md (section `viola_envs`) for the contract.
"""

from __future__ import annotations

import copy
import importlib
import logging
import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import robosuite  # noqa: E402
import robosuite.macros  # noqa: E402
from robosuite.controllers import load_composite_controller_config  # noqa: E402
from robosuite.utils.errors import robosuiteError  # noqa: E402

from .base import ViolaTableEnv  # noqa: E402
from .fast_osc import enable_fast_osc  # noqa: E402
from .gl_order import load_triton_before_gl  # noqa: E402
from .meshes import validate_render_quality  # noqa: E402

robosuite.macros.IMAGE_CONVENTION = "opencv"

logger = logging.getLogger(__name__)

TASKS = ("sorting", "stacking", "kitchen")
VARIANTS = ("canonical", "placement", "distractor", "camera_jitter")
CONTROLLERS = ("OSC_POSITION", "OSC_POSE")
PROPRIO_KEYS = (
    "robot0_joint_pos",
    "robot0_gripper_qpos",
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_joint_vel",
    "robot0_gripper_qvel",
)
IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")
_BAD_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADCTRL,
)
# errors a diverging simulation can raise inside robosuite's controller or MuJoCo
_SIM_ERRORS = (mujoco.FatalError, robosuiteError, FloatingPointError, np.linalg.LinAlgError)


def _task_class(task: str) -> type[ViolaTableEnv]:
    modules = {
        "sorting": ("viola_envs.sorting", "SortingEnv"),
        "stacking": ("viola_envs.stacking", "StackingEnv"),
        "kitchen": ("viola_envs.kitchen", "KitchenEnv"),
    }
    module, name = modules[task]
    return getattr(importlib.import_module(module), name)


def subgoal_names(task: str) -> tuple[str, ...]:
    """The sub-goals of ``task`` in its order (``SUBGOALS`` of its env class; docs/tasks.md)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {TASKS}")
    return tuple(_task_class(task).SUBGOALS)


def controller_config(controller: str) -> dict:
    """robosuite composite controller config for the Panda: OSC_POSE (7-D) or OSC_POSITION (4-D)."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; valid: {', '.join(CONTROLLERS)}")
    cfg = copy.deepcopy(load_composite_controller_config(robot="Panda"))
    arm = cfg["body_parts"]["right"]
    if controller == "OSC_POSITION":
        arm["type"] = "OSC_POSITION"
        arm["output_max"] = list(arm["output_max"][:3])
        arm["output_min"] = list(arm["output_min"][:3])
    return cfg


def _validate(task: str, variant: str) -> None:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; valid variants: {', '.join(VARIANTS)}")


def restart_controllers(env) -> None:  # noqa: ANN001  (any robosuite env)
    """Restart ``env``'s controllers at the loaded state (see `TaskEnv._restart_controllers`)."""
    data = env.sim.data
    data.qacc_warmstart[:] = 0
    for robot in env.robots:
        for controller in robot.composite_controller.part_controllers.values():
            if hasattr(controller, "update_initial_joints") and hasattr(controller, "qpos_index"):
                controller.update_initial_joints(np.array(data.qpos[controller.qpos_index]))


def check_action(action: Any, action_dim: int, controller: str) -> np.ndarray:
    """``action`` as a float64 array clipped to [-1, 1], or a clear error (any robosuite env's actions)."""
    fix = f"pass a ({action_dim},) float array in [-1, 1] (env.action_dim values for {controller})"
    try:
        a = np.asarray(action)
    except ValueError as e:  # ragged nested sequences
        raise ValueError(f"action {action!r:.80} is not an array ({e}); {fix}") from e
    if a.dtype.kind not in "fiu":  # bool, complex, strings, objects (None) are no actions
        raise TypeError(f"action has dtype {a.dtype} ({action!r:.60}); {fix}")
    if a.shape != (action_dim,):
        raise ValueError(
            f"action has shape {a.shape}, expected ({action_dim},) for controller {controller}; {fix}"
        )
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action contains NaN or inf: {a}; {fix}")
    return np.clip(a, -1.0, 1.0)


def check_flat_state(env, state: Any, what: str) -> np.ndarray:  # noqa: ANN001  (any robosuite env)
    """``state`` as the float64 flat MuJoCo state (time, qpos, qvel) of ``env``'s model, or a ValueError."""
    state = np.asarray(state, dtype=np.float64)
    expected = 1 + env.sim.model.nq + env.sim.model.nv
    if state.shape != (expected,):
        raise ValueError(f"state has shape {state.shape}, expected ({expected},) for {what}")
    return state


class TaskEnv:
    """One viola_envs task over a robosuite environment, with a numpy dict interface.

    Build with `make_task`. See docs/architecture.md for the observation keys and semantics.
    """

    def __init__(
        self,
        task: str,
        variant: str = "canonical",
        *,
        controller: str = "OSC_POSITION",
        image_size: int = 128,
        camera_obs: bool = True,
        gt_boxes: bool = False,
        horizon: int | None = None,
        control_freq: float = 20,
        render_quality: str = "fast",
        fast_controller: bool = True,
    ):
        _validate(task, variant)
        self.render_quality = validate_render_quality(render_quality)
        self.task = task
        self.variant = variant
        self.controller = controller
        self.image_size = int(image_size)
        self.camera_obs = bool(camera_obs)
        self.gt_boxes = bool(gt_boxes)
        self.control_freq = control_freq
        cls = _task_class(task)
        load_triton_before_gl()  # before robosuite makes its GL context (see envs/gl_order.py)
        self.env: ViolaTableEnv = cls(
            variant=variant,
            controller_configs=controller_config(controller),
            image_size=self.image_size,
            control_freq=control_freq,
            render_quality=self.render_quality,
        )
        # robosuite's OSC, gripper and control bookkeeping with the same torques bit for bit and far less
        # Python per substep (`viola_envs.fast_osc`); False where a configuration is not reproduced exactly
        self.fast_controller = bool(fast_controller) and enable_fast_osc(self.env)
        self._horizon_arg = horizon
        self.horizon = int(horizon) if horizon is not None else int(cls.HORIZONS[variant])
        self.action_dim = int(self.env.action_dim)
        self.n_max_boxes = int(self.env.N_MAX_BOXES)
        self._step = 0
        self._done = False
        self._raw_obs: dict = {}
        self._ever_reset = False
        #: the task's sub-goals (`ViolaTableEnv.SUBGOALS`); ``info["subgoals"]`` says which the episode reached
        self.subgoal_names: tuple[str, ...] = tuple(cls.SUBGOALS)
        self._reached = np.zeros(len(self.subgoal_names), dtype=bool)

    # ------------------------------------------------------------------ spec
    def obs_spec(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """{key: (shape, dtype)} of the observations `reset`/`step` return with the current settings."""
        spec = {}
        if self.camera_obs:
            for k in IMAGE_KEYS:
                spec[k] = ((self.image_size, self.image_size, 3), np.dtype(np.uint8))
        dims = {"robot0_joint_pos": 7, "robot0_gripper_qpos": 2, "robot0_eef_pos": 3, "robot0_eef_quat": 4}
        dims.update({"robot0_joint_vel": 7, "robot0_gripper_qvel": 2})
        for k in PROPRIO_KEYS:
            spec[k] = ((dims[k],), np.dtype(np.float64))
        spec["object"] = ((self.env.object_state().shape[0],), np.dtype(np.float64))
        if self.gt_boxes:
            spec["gt_boxes"] = ((self.n_max_boxes, 4), np.dtype(np.float32))
            spec["gt_boxes_valid"] = ((self.n_max_boxes,), np.dtype(bool))
        return spec

    # ------------------------------------------------------------------ reset / step
    def reset(
        self,
        seed: int | None = None,
        initial_state: np.ndarray | None = None,
        episode_index: int | None = None,
    ) -> dict[str, np.ndarray]:
        """Start an episode: ``seed`` drives placement and initial joint noise; ``initial_state`` (a flat
        state from `get_state`) restores a scene exactly; ``episode_index`` picks the camera_jitter pose
        (``i mod 5``; drawn from the seed when None)."""
        if seed is None:
            seed = int(np.random.default_rng().integers(2**31))
        self.env.rng = np.random.default_rng(seed)
        if self.variant == "camera_jitter":
            if episode_index is None:
                episode_index = int(np.random.default_rng([seed, 1]).integers(5))
            self.env.set_camera_pose_index(episode_index)
        self.env.reset()
        self._ever_reset = True
        if initial_state is not None:
            return self.reset_to(initial_state)
        return self._begin()

    def reset_to(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Load a flat MuJoCo state (time, qpos, qvel) and return the observation there."""
        state = check_flat_state(self.env, state, f"task {self.task!r}")
        if not self._ever_reset:
            # robosuite initialises parts of the scene that are not in the flat state (e.g. visual settings)
            # in its first reset: a freshly built env would render a loaded state slightly differently
            self.reset(seed=0)
        self.env.sim.set_state_from_flattened(state)
        self.env.sim.forward()
        self._restart_controllers()
        self.env.restore_task_state()
        return self._begin()

    def _restart_controllers(self) -> None:
        """Make the controllers start from the loaded state, as after a reset that sampled it.

        robosuite's reset builds the controllers at the pose it samples: the OSC's orientation goal (held
        fixed by OSC_POSITION) and its nullspace posture are that pose. Loading a state afterwards would keep
        the goals of the scene the reset drew (a random one when no seed is given), so the same stored scene
        would play out differently from one call to the next. The solver's warm start is cleared too, as a
        reset clears it."""
        restart_controllers(self.env)

    def _begin(self) -> dict[str, np.ndarray]:
        self._step = 0
        self._done = False
        self._raw_obs = self.env._get_observations(force_update=True)
        self.env.mark_episode_start()
        self._reached = np.asarray(self.env.subgoal_states(), dtype=bool).copy()
        return self._get_obs()

    def subgoals_reached(self) -> dict[str, bool]:
        """{sub-goal: reached at some step of this episode} (`ViolaTableEnv.SUBGOALS`, in the task's order)."""
        return dict(zip(self.subgoal_names, self._reached.tolist()))

    def _check_action(self, action) -> np.ndarray:
        return check_action(action, self.action_dim, self.controller)

    def step(self, action) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        """Apply one control step. Returns (obs, reward, terminated, truncated, info)."""
        if self._done:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        a = self._check_action(action)
        warn_before = self._warning_count()
        failure = False
        try:
            self.env.step(a)
            # sync derived quantities (xpos, sites) with the integrated qpos, so an observation depends
            # on the flat state only (reset_to(get_state()) then reproduces it exactly)
            self.env.sim.forward()
            self._raw_obs = self.env._get_observations(force_update=True)
        except _SIM_ERRORS as err:
            logger.warning("%s: simulation failure at step %d: %s", self.task, self._step, err)
            failure = True
        data = self.env.sim.data
        if self._warning_count() > warn_before or not (
            np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
        ):
            if not failure:
                logger.warning("%s: simulation became unstable at step %d", self.task, self._step)
            failure = True
        self._step += 1
        if not failure:
            self._reached |= np.asarray(self.env.subgoal_states(), dtype=bool)
        success = (not failure) and bool(self.env._check_success())
        reward = 1.0 if success else 0.0
        terminated = success
        truncated = failure or (self._step >= self.horizon and not terminated)
        self._done = terminated or truncated
        obs = self._safe_obs() if failure else self._get_obs()
        info = {
            "success": bool(success), "sim_failure": bool(failure), "step": self._step,
            "subgoals": self._reached.copy(),
        }  # fmt: skip
        return obs, float(reward), bool(terminated), bool(truncated), info

    def _warning_count(self) -> int:
        w = self.env.sim.data.warning
        return int(sum(w[int(k)].number for k in _BAD_WARNINGS))

    def _safe_obs(self) -> dict[str, np.ndarray]:
        """Observation after a simulation failure: finite values of the right shapes (zeros)."""
        return {k: np.zeros(shape, dtype=dtype) for k, (shape, dtype) in self.obs_spec().items()}

    # ------------------------------------------------------------------ observations
    def _get_obs(self) -> dict[str, np.ndarray]:
        raw = self._raw_obs
        obs: dict[str, np.ndarray] = {}
        if self.camera_obs:
            obs.update(self.env.render_images())
        for k in PROPRIO_KEYS:
            obs[k] = np.array(raw[k], dtype=np.float64)
        obs["object"] = self.env.object_state()
        if self.gt_boxes:
            obs["gt_boxes"], obs["gt_boxes_valid"] = self.env.render_gt_boxes()
        return obs

    def render_obs(self) -> dict[str, np.ndarray]:
        """The image observations (and gt boxes when enabled) at the current state."""
        obs = self.env.render_images()
        if self.gt_boxes:
            obs["gt_boxes"], obs["gt_boxes_valid"] = self.env.render_gt_boxes()
        return obs

    def render_gt_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """(N_max, 4) float32 XYXY agentview boxes and (N_max,) bool valid mask at the current state."""
        return self.env.render_gt_boxes()

    def set_camera_obs(self, enabled: bool) -> None:
        """Turn image rendering in `reset`/`step` on or off (no rebuild)."""
        self.camera_obs = bool(enabled)

    def set_camera_pose_index(self, index: int | None) -> None:
        """Camera-jitter pose ``index mod 5`` for the agentview camera (None: nominal pose), applied now."""
        self.env.set_camera_pose_index(index)

    # ------------------------------------------------------------------ state / meta
    def get_state(self) -> np.ndarray:
        """Flat MuJoCo state (time, qpos, qvel), float64."""
        return np.array(self.env.sim.get_state().flatten(), dtype=np.float64)

    def object_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{name: (pos(3), quat_wxyz(4))} of the task objects (privileged)."""
        return self.env.object_poses()

    def is_success(self) -> bool:
        return bool(self.env._check_success())

    @property
    def step_count(self) -> int:
        return self._step

    def env_args(self) -> dict:
        """robomimic-style, JSON-able; ``make_task(**env_args()["env_kwargs"])`` rebuilds this env."""
        return {
            "env_name": self.task,
            "type": 1,
            "env_kwargs": {
                "task": self.task,
                "variant": self.variant,
                "controller": self.controller,
                "image_size": self.image_size,
                "camera_obs": self.camera_obs,
                "gt_boxes": self.gt_boxes,
                "horizon": self._horizon_arg,
                "control_freq": self.control_freq,
                "render_quality": self.render_quality,
            },
        }

    def model_xml(self) -> str:
        return self.env.sim.model.get_xml()

    def close(self) -> None:
        self.env.close()

    def __repr__(self) -> str:
        return f"TaskEnv(task={self.task!r}, variant={self.variant!r}, controller={self.controller!r})"


def make_task(
    task: str,
    variant: str = "canonical",
    *,
    controller: str = "OSC_POSITION",
    image_size: int = 128,
    camera_obs: bool = True,
    gt_boxes: bool = False,
    horizon: int | None = None,
    control_freq: float = 20,
    render_quality: str = "fast",
    fast_controller: bool = True,
) -> TaskEnv:
    """Build a `TaskEnv` for ``task`` in {"sorting", "stacking", "kitchen"} and one of `VARIANTS`.

    ``render_quality``: "fast" (decimated visual meshes, geoms outside a camera's view skipped, coarser
    primitives; physics unchanged, `viola_envs.meshes`) or "full" (robosuite's meshes and settings).
    ``fast_controller``: compute robosuite's OSC torques with `viola_envs.fast_osc` (identical numbers)."""
    return TaskEnv(
        task,
        variant,
        controller=controller,
        image_size=image_size,
        camera_obs=camera_obs,
        gt_boxes=gt_boxes,
        horizon=horizon,
        control_freq=control_freq,
        render_quality=render_quality,
        fast_controller=fast_controller,
    )
