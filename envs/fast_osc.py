"""A faster drop-in for robosuite's Operational Space Controller (OSC) that computes exactly its torques.

Why: robosuite runs the arm's OSC, the gripper controller and the robot's control bookkeeping in Python at
every physics substep (25 per control step at 20 Hz), and that Python code (short-lived arrays, name-to-id
look-ups, property chains, repeated Jacobian queries, action limits rebuilt three times per substep) costs
more than MuJoCo's own step. The OSC math itself is small: the numba-compiled ``opspace_matrices`` is most
of what remains.

What `enable_fast_osc(env)` does, in place on an existing robosuite env (as built by `viola_envs`):

- the arm controller of every robot, a robosuite ``OperationalSpaceController``, has its class switched to
  `FastOperationalSpaceController` (a subclass): the same object, so its whole state (goal, gains, limits,
  origin, initial joints, goal update mode) is kept, and ``set_goal``, ``reset_goal`` and the rest are
  robosuite's own. Only ``update`` and ``run_controller`` are replaced: they read the raw ``MjModel`` /
  ``MjData`` arrays through views and index arrays built once per sim, fill both site Jacobians with one
  ``mujoco.mj_jacSite`` call, take the arm block of the mass matrix straight from ``qM`` through an index
  map probed once from ``mj_fullM`` (and checked against it), write into preallocated buffers (``J_pos`` and
  ``J_ori`` become row views of ``J_full``, ``ref_pos_vel`` / ``ref_ori_vel`` halves of one 6-vector) and
  evaluate the position and orientation terms as 6-vectors;
- the gripper controller, a ``SimpleGripController`` without interpolator, likewise becomes
  `FastSimpleGripController` (its actuator scaling terms are computed once, with robosuite's formula);
- the robot's ``control`` and the env's ``_pre_action`` get a fast path for the substeps between policy
  steps (the policy step itself runs robosuite's code, which sets the goals and fills the proprioception
  buffers): the duplicate ``update_state`` call and the ``action_dim`` recomputations per substep are
  skipped; the origin update, the part controllers in order, the clipping to ``actuator_ctrlrange`` and the
  writes to ``data.ctrl`` are done as robosuite does them. These two are applied only where the robot / env
  classes do not override those methods;
- an instance hook on the env's ``_reset_internal`` re-applies all of it after every ``env.reset()``:
  robosuite re-creates the robots' controllers at every reset (``Robot.reset`` calls ``_load_controller``,
  hard reset or not) and the robots themselves, with a new sim, on a hard reset. So the caller applies
  `enable_fast_osc` once per env; `disable_fast_osc(env)` restores robosuite's classes and methods.

How equality is guaranteed: the torques are bitwise identical to robosuite 1.5.2's, not merely close. The
fast code evaluates robosuite's formulas with the same floating-point operations in the same order:

- the matrix work is done by the very functions robosuite calls (``opspace_matrices``,
  ``orientation_error``, ``nullspace_torques``, looked up in robosuite's OSC module, numba-compiled or not as
  robosuite configures them) on arguments of the same dtype, shape and memory layout (the mass matrix is
  Fortran-ordered like robosuite's fancy-indexing result: a C-ordered copy makes numba run other BLAS calls
  and changes the last bits);
- every ``np.dot`` robosuite does in numpy is done in numpy with operands of the same shape and layout (so
  the same BLAS kernel runs on the same numbers), e.g. the site velocities are still ``(3, nv)`` Jacobians
  times the full ``qvel``; elementwise arithmetic is exact in any grouping into arrays;
- values robosuite copies out of MuJoCo (site poses, Jacobian columns, mass matrix entries, bias forces) are
  copied, never recomputed. One term is skipped: robosuite subtracts the velocity of the arm's base site,
  which for a base welded to the world is a zero Jacobian times ``qvel``, i.e. +0.0, and x - (+0.0) is x.

The tests compare the torques of both controllers at recorded and random states (bitwise) and the MuJoCo
states of a fast and a robosuite env along whole trajectories (bitwise). Any configuration whose code path
is not reproduced is refused: `enable_fast_osc` returns False, logs the reason at debug level and leaves
robosuite's controllers in place (another robosuite version, controller subclasses, interpolators, variable
impedance modes, several reference sites, non-robosuite envs).
"""

from __future__ import annotations

import logging
import types
from typing import Any

import mujoco
import numpy as np
import robosuite
from robosuite.controllers.composite.composite_controller import CompositeController
from robosuite.controllers.parts.arm import osc as _osc_module
from robosuite.controllers.parts.arm.osc import OperationalSpaceController
from robosuite.controllers.parts.gripper.simple_grip import SimpleGripController
from robosuite.environments.robot_env import RobotEnv
from robosuite.robots.fixed_base_robot import FixedBaseRobot

try:  # the ufunc np.clip(a, lo, hi) dispatches to, without its Python-level argument handling
    from numpy._core.umath import clip as _clip
except ImportError:  # numpy < 1.26
    from numpy.core.umath import clip as _clip

__all__ = [
    "FastOperationalSpaceController",
    "FastSimpleGripController",
    "SUPPORTED_ROBOSUITE_VERSIONS",
    "disable_fast_osc",
    "enable_fast_osc",
    "fast_osc_enabled",
]

logger = logging.getLogger(__name__)

#: robosuite versions whose OSC / gripper / robot control code this module reproduces.
SUPPORTED_ROBOSUITE_VERSIONS = ("1.5.2",)

_ENV_FLAG = "_fast_osc_enabled"
_ROBOT_PLAN = "_fast_osc_plan"
_dot = np.dot


def _index_array(index: Any) -> np.ndarray:
    return np.asarray(index, dtype=np.intp).reshape(-1)


def _as_slice(index: np.ndarray) -> slice | None:
    """``index`` as an equivalent slice when it is a contiguous ascending range, else None."""
    if index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
        return slice(int(index[0]), int(index[0]) + index.size)
    return None


# ---------------------------------------------------------------------------------------------- arm (OSC)
class _OscBindings:
    """Raw MuJoCo views and index maps of one OSC controller on one sim (rebuilt when the sim changes)."""

    def __init__(self, ctrl: OperationalSpaceController):
        sim = ctrl.sim
        self.sim = sim
        self.m = m = sim.model._model
        self.d = d = sim.data._data
        nv = m.nv
        self.qpos = d.qpos
        self.qvel = d.qvel
        self.qM = d.qM
        self.qpos_idx = _index_array(ctrl.qpos_index)
        self.qvel_idx = qvel_idx = _index_array(ctrl.qvel_index)
        n = qvel_idx.size
        if ctrl.J_full.shape != (6, n) or np.shape(ctrl.kp) != (6,) or np.shape(ctrl.kd) != (6,):
            raise ValueError("controller Jacobian or gain shapes do not match its qvel index")
        qvel_slice = _as_slice(qvel_idx)
        # gravity compensation qfrc_bias[qvel_index]: a live view where the index is a contiguous range
        self.qfrc_bias = d.qfrc_bias
        self.bias_view = d.qfrc_bias[qvel_slice] if qvel_slice is not None else None

        self.ref_sid = int(sim.model.site_name2id(ctrl.ref_name))
        self.ref_xpos = d.site_xpos[self.ref_sid]
        self.ref_xmat = d.site_xmat[self.ref_sid].reshape(3, 3)
        # (3, nv) C-contiguous Jacobians (the rows of one buffer), as robosuite's get_site_jac{p,r} give them,
        # filled by one mj_jacSite call (MuJoCo computes the two independently)
        self.jac = np.zeros((6, nv))
        self.jacp = self.jac[:3]
        self.jacr = self.jac[3:]
        base_name = f"{ctrl.naming_prefix}{ctrl.part_name}_center"
        self.base_sid = int(sim.model.site_name2id(base_name))
        # robosuite subtracts the base site's velocity (Jacobian times qvel). For a site on a body welded to the
        # world that Jacobian is exactly zero, the velocity +0.0 and x - (+0.0) is x bitwise: it is skipped.
        self.base_welded = int(m.body_weldid[m.site_bodyid[self.base_sid]]) == 0
        self.base_jacp = np.zeros((3, nv))
        self.base_jacr = np.zeros((3, nv))
        self._build_mass_map(ctrl)

    def _build_mass_map(self, ctrl: OperationalSpaceController) -> None:
        """Where each entry of robosuite's ``mass_matrix[q, :][:, q]`` comes from in ``qM``."""
        m, nv, nM = self.m, self.m.nv, self.m.nM
        q = list(ctrl.qvel_index)
        full = np.full((nv, nv), np.nan)
        mujoco.mj_fullM(m, full, np.arange(1, nM + 1, dtype=np.float64))
        block = full[q, :][:, q]  # robosuite's indexing expression: also gives its memory layout
        if not np.all(np.isfinite(block)):
            raise ValueError("mj_fullM left entries of the arm block unwritten")
        src = np.rint(block).astype(np.intp) - 1  # -1: structural zero
        if not np.array_equal(src + 1.0, block) or src.max() >= nM:
            raise ValueError("mj_fullM is not a plain copy of qM entries")
        self.mass_zero = src < 0
        if not self.mass_zero.any():
            self.mass_zero = None
        # reproduce robosuite's layout (numpy makes this fancy-indexing result Fortran-ordered)
        self.mass_fortran = bool(block.flags.f_contiguous and not block.flags.c_contiguous)
        self.mass_src = np.ascontiguousarray(src.T if self.mass_fortran else src)
        # second probe with random values: the map reproduces mj_fullM exactly
        values = np.random.default_rng(0).standard_normal(nM)
        full[:] = np.nan
        mujoco.mj_fullM(m, full, values)
        got, expected = self.mass_matrix(values), full[q, :][:, q]
        if not np.array_equal(got, expected) or got.flags.f_contiguous != expected.flags.f_contiguous:
            raise ValueError("mass matrix index map does not reproduce mj_fullM")

    def mass_matrix(self, qM: np.ndarray) -> np.ndarray:
        out = qM.take(self.mass_src, mode="wrap")
        if self.mass_fortran:
            out = out.T
        if self.mass_zero is not None:
            out[self.mass_zero] = 0.0
        return out


def _osc_unsupported(ctrl: Any) -> str | None:
    """Why ``ctrl`` cannot be switched to the fast OSC (None: it can)."""
    if type(ctrl) not in (OperationalSpaceController, FastOperationalSpaceController):
        return f"arm controller is a {type(ctrl).__name__}, not robosuite's OperationalSpaceController"
    if ctrl.interpolator_pos is not None or ctrl.interpolator_ori is not None:
        return "OSC interpolators are not supported"
    if ctrl.impedance_mode != "fixed":
        return f"OSC impedance_mode {ctrl.impedance_mode!r} is not supported (only 'fixed')"
    if ctrl.input_ref_frame not in ("base", "world"):
        return f"OSC input_ref_frame {ctrl.input_ref_frame!r} is not supported"
    if ctrl.input_type not in ("delta", "absolute"):
        return f"OSC input_type {ctrl.input_type!r} is not supported"
    if not isinstance(ctrl.ref_name, str) or ctrl.num_ref_sites != 1:
        return "OSC with several (or no) reference sites is not supported"
    return None


class FastOperationalSpaceController(OperationalSpaceController):
    """robosuite's ``OperationalSpaceController`` with ``update`` and ``run_controller`` rewritten for speed.

    Not constructed directly: `enable_fast_osc` switches the class of an existing controller (see the module
    docstring); ``set_goal``, ``reset_goal`` and the rest are robosuite's.
    """

    _fast_b: _OscBindings | None = None

    def _fast_setup(self) -> None:
        """Bind to the sim and lay out the state buffers (the same values, fewer numpy calls per update)."""
        self._fast_b = None
        b = self._fast_bindings()
        # J_pos / J_ori become the rows of J_full (C-contiguous (3, n) views: the same arrays to numba);
        # ref_pos_vel / ref_ori_vel the halves of one 6-vector
        J_full = np.zeros(self.J_full.shape)
        J_full[:3] = self.J_pos
        J_full[3:] = self.J_ori
        self.J_full, self.J_pos, self.J_ori = J_full, J_full[:3], J_full[3:]
        vel = np.concatenate([self.ref_pos_vel, self.ref_ori_vel]).astype(np.float64)
        self._fast_vel, self.ref_pos_vel, self.ref_ori_vel = vel, vel[:3], vel[3:]
        self._fast_err = np.zeros(6)
        self._fast_base_vel = np.zeros(6)
        self._fast_wrench = np.zeros(6)
        if b.bias_view is None:
            logger.debug("arm qvel index is not a contiguous range: slower gravity compensation gather")

    def _fast_bindings(self) -> _OscBindings:
        b = self._fast_b
        if b is None or b.sim is not self.sim or b.d is not self.sim.data._data:
            b = self._fast_b = _OscBindings(self)
        return b

    def update(self, force: bool = False) -> None:
        if not (self.new_update or force):
            return
        if not self.lite_physics or force:
            self.sim.forward()
        b = self._fast_b
        if b is None or b.sim is not self.sim or b.d is not self.sim.data._data:
            b = self._fast_bindings()
        qvel = b.qvel
        # reference site pose, velocity and Jacobians (robosuite's Controller._update_single_reference)
        self.ref_pos[...] = b.ref_xpos
        self.ref_ori_mat[...] = b.ref_xmat
        mujoco.mj_jacSite(b.m, b.d, b.jacp, b.jacr, b.ref_sid)
        _dot(b.jacp, qvel, out=self.ref_pos_vel)
        _dot(b.jacr, qvel, out=self.ref_ori_vel)
        b.jac.take(b.qvel_idx, axis=1, out=self.J_full, mode="wrap")  # also fills its views J_pos, J_ori
        # joint state and the arm block of the mass matrix: fresh arrays at each update, as in robosuite
        self.joint_pos = b.qpos.take(b.qpos_idx)
        self.joint_vel = qvel.take(b.qvel_idx)
        self.mass_matrix = b.mass_matrix(b.qM)
        self.new_update = False

    def run_controller(self) -> np.ndarray:
        if self.interpolator_pos is not None or self.interpolator_ori is not None:
            # configured after the switch: robosuite's code path (with this class's exact update)
            return OperationalSpaceController.run_controller(self)
        self.update()
        b = self._fast_b
        if b is None or b.sim is not self.sim or b.d is not self.sim.data._data:
            b = self._fast_bindings()
        osc = _osc_module
        if self.input_ref_frame == "base":
            origin_ori = self.origin_ori
            desired_world_pos = self.origin_pos + _dot(origin_ori, self.goal_pos)
            desired_world_ori = _dot(origin_ori, self.goal_ori)
        elif self.input_ref_frame == "world":
            desired_world_pos = self.goal_pos
            desired_world_ori = self.goal_ori
        else:
            raise ValueError
        # errors as 6-vectors [position, orientation]: the same elementwise operations as robosuite's
        # separate 3-vectors (F = kp * err + kd * vel_err)
        err = self._fast_err
        np.subtract(desired_world_pos, self.ref_pos, out=err[:3])
        err[3:] = osc.orientation_error(desired_world_ori, self.ref_ori_mat)
        if b.base_welded:
            vel_error = -self._fast_vel
        else:
            base_vel = self._fast_base_vel
            mujoco.mj_jacSite(b.m, b.d, b.base_jacp, b.base_jacr, b.base_sid)
            _dot(b.base_jacp, b.qvel, out=base_vel[:3])
            _dot(b.base_jacr, b.qvel, out=base_vel[3:])
            vel_error = -(self._fast_vel - base_vel)
        desired = err * self.kp + vel_error * self.kd

        mass_matrix = self.mass_matrix
        J_full = self.J_full
        lambda_full, lambda_pos, lambda_ori, nullspace_matrix = osc.opspace_matrices(
            mass_matrix, J_full, self.J_pos, self.J_ori
        )
        if self.uncoupling:
            decoupled_wrench = self._fast_wrench
            _dot(lambda_pos, desired[:3], out=decoupled_wrench[:3])
            _dot(lambda_ori, desired[3:], out=decoupled_wrench[3:])
        else:
            decoupled_wrench = _dot(lambda_full, desired)

        torques = _dot(J_full.T, decoupled_wrench)
        torques += b.bias_view if b.bias_view is not None else b.qfrc_bias.take(b.qvel_idx)
        torques += osc.nullspace_torques(
            mass_matrix, nullspace_matrix, self.initial_joint, self.joint_pos, self.joint_vel
        )
        self.torques = torques
        self.new_update = True
        return torques


# ---------------------------------------------------------------------------------------------- gripper
def _grip_unsupported(ctrl: Any) -> str | None:
    if type(ctrl) not in (SimpleGripController, FastSimpleGripController):
        return f"gripper controller is a {type(ctrl).__name__}, not robosuite's SimpleGripController"
    if ctrl.interpolator is not None:
        return "gripper interpolator is not supported"
    return None


class _GripBindings:
    """Raw views, index arrays and robosuite's actuator scaling terms of one gripper controller on one sim."""

    def __init__(self, ctrl: SimpleGripController):
        self.d = d = ctrl.sim.data._data
        self.actuator_min, self.actuator_max = ctrl.actuator_min, ctrl.actuator_max
        self.qpos, self.qvel = d.qpos, d.qvel
        self.qpos_idx = _index_array(ctrl.qpos_index)
        self.qvel_idx = _index_array(ctrl.qvel_index)
        # SimpleGripController.run_controller's formula, evaluated once instead of at every substep
        ctrl_range = np.stack([ctrl.actuator_min, ctrl.actuator_max], axis=-1)
        self.bias = 0.5 * (ctrl_range[:, 1] + ctrl_range[:, 0])
        self.weight = 0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0])

    def valid_for(self, ctrl: SimpleGripController) -> bool:
        return (
            self.d is ctrl.sim.data._data
            and self.actuator_min is ctrl.actuator_min
            and self.actuator_max is ctrl.actuator_max
        )


class FastSimpleGripController(SimpleGripController):
    """robosuite's ``SimpleGripController`` (no interpolator) with ``update`` / ``run_controller`` sped up.

    Like `FastOperationalSpaceController`, only reached by switching the class of an existing controller.
    """

    _fast_g: _GripBindings | None = None

    def _fast_bindings(self) -> _GripBindings:
        g = self._fast_g
        if g is None or not g.valid_for(self):
            g = self._fast_g = _GripBindings(self)
        return g

    def update(self, force: bool = False) -> None:
        if self.new_update or force:
            g = self._fast_bindings()
            self.joint_pos = g.qpos.take(g.qpos_idx)
            self.joint_vel = g.qvel.take(g.qvel_idx)
            self.new_update = False

    def run_controller(self) -> np.ndarray:
        if self.interpolator is not None:  # configured after the switch: robosuite's code path
            return SimpleGripController.run_controller(self)
        if self.goal_qvel is None:
            self.set_goal(np.zeros(self.control_dim))
        self.update()
        desired_qvel = np.array(self.goal_qvel)
        self.vels = desired_qvel
        if self.use_action_scaling:
            g = self._fast_bindings()
            self.vels = g.bias + g.weight * desired_qvel
        self.new_update = True
        return self.vels


# ---------------------------------------------------------------------------------------------- robot
class _RobotPlan:
    """What the fast substep path of one robot needs, built for one composite controller on one sim."""

    def __init__(self, robot: Any):
        cc = robot.composite_controller
        sim = robot.sim
        self.cc = cc
        self.sim = sim
        self.d = d = sim.data._data
        m = sim.model._model
        self.ctrl = d.ctrl
        self.ctrlrange = m.actuator_ctrlrange
        self.origins = []
        for arm in cc.arms:
            c = cc.part_controllers[arm]
            sid = int(sim.model.site_name2id(f"{c.naming_prefix}{c.part_name}_center"))
            self.origins.append((c, d.site_xpos[sid], d.site_xmat[sid].reshape([3, 3])))
        # per part: actuator index and its ctrlrange columns (live views of the model where the index is a
        # contiguous range, else None: gathered at each call like robosuite does)
        self.actuators = {}
        for name in cc.part_controllers:
            if name in robot._ref_actuators_indexes_dict:
                idx = _index_array(robot._ref_actuators_indexes_dict[name])
                sl = _as_slice(idx)
                if sl is not None:
                    self.actuators[name] = (sl, self.ctrlrange[sl, 0], self.ctrlrange[sl, 1])
                else:
                    self.actuators[name] = (idx, None, None)

    def valid_for(self, robot: Any) -> bool:
        return (
            robot.composite_controller is self.cc and robot.sim is self.sim and robot.sim.data._data is self.d
        )


def _robot_fast_unsupported(robot: Any) -> str | None:
    if type(robot).control is not FixedBaseRobot.control:
        return f"{type(robot).__name__}.control is not FixedBaseRobot.control"
    cc = robot.composite_controller
    if cc is None or type(cc) is not CompositeController:
        return f"composite controller {type(cc).__name__} is not robosuite's BASIC CompositeController"
    return None


def _fast_control(self: Any, action: Any, policy_step: bool = False) -> None:
    """``FixedBaseRobot.control`` with a fast path for the substeps between policy steps."""
    plan = self.__dict__.get(_ROBOT_PLAN)
    if policy_step or plan is None or not plan.valid_for(self):
        type(self).control(self, action, policy_step=policy_step)
        if plan is None or not plan.valid_for(self):
            self.__dict__[_ROBOT_PLAN] = _RobotPlan(self) if _robot_fast_unsupported(self) is None else None
        return
    # CompositeController.update_state (robosuite calls it twice per substep; the values are the same)
    for c, xpos, xmat in plan.origins:
        c.update_origin(np.array(xpos), np.array(xmat))
    # CompositeController.run_controller without its update_state, then FixedBaseRobot.control's writes
    cc = plan.cc
    applied = cc._applied_action_dict
    applied.clear()
    enabled = self._enabled_parts
    for part_name, controller in cc.part_controllers.items():
        if enabled.get(part_name, False):
            applied[part_name] = controller.run_controller()
    ctrl, actuators = plan.ctrl, plan.actuators
    for part_name, applied_action in applied.items():
        idx, low, high = actuators[part_name]
        if low is None:
            low, high = plan.ctrlrange[idx, 0], plan.ctrlrange[idx, 1]
        ctrl[idx] = _clip(applied_action, low, high)


# ---------------------------------------------------------------------------------------------- env
def _fast_pre_action(self: Any, action: Any, policy_step: bool = False) -> None:
    """``RobotEnv._pre_action`` with the robots and their action dims cached at the last policy step."""
    robots = self.__dict__.get("_fast_osc_robots")
    if policy_step or robots is None:
        type(self)._pre_action(self, action, policy_step)
        self._fast_osc_robots = [(robot, robot.action_dim) for robot in self.robots]
        return
    assert len(action) == self.action_dim, (
        f"environment got invalid action dimension -- expected {self.action_dim}, got {len(action)}"
    )
    if len(robots) == 1:  # its action is the whole action (asserted above)
        robots[0][0].control(action, policy_step=False)
        return
    cutoff = 0
    for robot, dim in robots:
        robot.control(action[cutoff : cutoff + dim], policy_step=False)
        cutoff += dim


def _reset_internal_hook(self: Any) -> None:
    self.__dict__.pop("_fast_osc_robots", None)
    type(self)._reset_internal(self)
    if not _apply(self):
        logger.debug("fast OSC could not be re-applied after reset; robosuite's controllers are in use")


def _arm_controllers(robot: Any) -> list[Any]:
    cc = robot.composite_controller
    if cc is None:
        return []
    return [cc.part_controllers[arm] for arm in robot.arms if arm in cc.part_controllers]


def _check(env: Any) -> str | None:
    """Why the fast path cannot be applied to ``env`` (None: it can)."""
    if robosuite.__version__ not in SUPPORTED_ROBOSUITE_VERSIONS:
        return f"robosuite {robosuite.__version__} is not one of {SUPPORTED_ROBOSUITE_VERSIONS}"
    if not isinstance(env, RobotEnv):
        return f"{type(env).__name__} is not a robosuite RobotEnv"
    if not env.robots:
        return "env has no robots"
    for robot in env.robots:
        arms = _arm_controllers(robot)
        if not arms:
            return f"robot {robot.name} has no arm controller"
        for ctrl in arms:
            reason = _osc_unsupported(ctrl)
            if reason is not None:
                return reason
            try:
                _OscBindings(ctrl)
            except (ValueError, KeyError) as err:
                return f"cannot bind the fast OSC: {err}"
    return None


def _apply(env: Any) -> bool:
    """Switch the controllers of ``env`` (idempotent); False (nothing changed) when unsupported."""
    reason = _check(env)
    if reason is not None:
        logger.debug("fast OSC not applied: %s", reason)
        _restore_controllers(env)
        return False
    for robot in env.robots:
        for ctrl in _arm_controllers(robot):
            ctrl.__class__ = FastOperationalSpaceController
            ctrl._fast_setup()
        cc = robot.composite_controller
        for name, ctrl in cc.part_controllers.items():
            if name in robot.arms:
                continue
            reason = _grip_unsupported(ctrl)
            if reason is None:
                ctrl.__class__ = FastSimpleGripController
                ctrl._fast_g = None
            else:
                logger.debug("fast gripper controller not applied to %s: %s", name, reason)
        reason = _robot_fast_unsupported(robot)
        robot.__dict__.pop(_ROBOT_PLAN, None)
        if reason is None:
            robot.control = types.MethodType(_fast_control, robot)
        else:
            _pop_hook(robot, "control", _fast_control)
            logger.debug("fast robot control path not applied: %s", reason)
    return True


def _pop_hook(obj: Any, name: str, func: Any) -> None:
    """Remove the instance attribute ``name`` of ``obj`` if it is ``func`` bound to ``obj``."""
    bound = obj.__dict__.get(name)
    if isinstance(bound, types.MethodType) and bound.__func__ is func:
        del obj.__dict__[name]


def _restore_controllers(env: Any) -> None:
    for robot in getattr(env, "robots", None) or []:
        _pop_hook(robot, "control", _fast_control)
        robot.__dict__.pop(_ROBOT_PLAN, None)
        cc = getattr(robot, "composite_controller", None)
        if cc is None:
            continue
        for ctrl in cc.part_controllers.values():
            if type(ctrl) is FastOperationalSpaceController:
                ctrl.__class__ = OperationalSpaceController
            elif type(ctrl) is FastSimpleGripController:
                ctrl.__class__ = SimpleGripController
            else:
                continue
            for key in [k for k in ctrl.__dict__ if k.startswith("_fast_")]:
                del ctrl.__dict__[key]


def enable_fast_osc(robosuite_env: Any) -> bool:
    """Switch ``robosuite_env``'s arm OSC controllers (and the per-substep control path) to the fast ones.

    In place and exact (see the module docstring). Returns True when applied; False, with the reason logged
    at debug level and robosuite's controllers left in place, for a configuration the fast path does not
    reproduce. Survives ``reset()`` (re-applied by a hook on the env's ``_reset_internal``), so call it once.
    """
    env = robosuite_env
    if not _apply(env):
        disable_fast_osc(env)  # also the env hooks of an earlier call
        return False
    d = env.__dict__
    d["_reset_internal"] = types.MethodType(_reset_internal_hook, env)
    if type(env)._pre_action is RobotEnv._pre_action:
        d["_pre_action"] = types.MethodType(_fast_pre_action, env)
    else:
        logger.debug("fast _pre_action not applied: %s overrides _pre_action", type(env).__name__)
    d.pop("_fast_osc_robots", None)
    d[_ENV_FLAG] = True
    logger.debug("fast OSC enabled on %s", type(env).__name__)
    return True


def disable_fast_osc(robosuite_env: Any) -> bool:
    """Undo `enable_fast_osc`: robosuite's controller classes and methods again. False if it was not on."""
    env = robosuite_env
    d = getattr(env, "__dict__", {})
    was_on = bool(d.pop(_ENV_FLAG, False))
    if was_on:
        _pop_hook(env, "_reset_internal", _reset_internal_hook)
        _pop_hook(env, "_pre_action", _fast_pre_action)
        d.pop("_fast_osc_robots", None)
    _restore_controllers(env)
    return was_on


def fast_osc_enabled(robosuite_env: Any) -> bool:
    """Whether every arm controller of ``robosuite_env`` currently is a `FastOperationalSpaceController`."""
    robots = getattr(robosuite_env, "robots", None) or []
    arms = [c for robot in robots for c in _arm_controllers(robot)]
    return bool(arms) and all(type(c) is FastOperationalSpaceController for c in arms)
