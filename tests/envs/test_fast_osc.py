"""viola_envs.fast_osc: the fast OSC path gives robosuite's torques and trajectories exactly, survives resets,
and refuses configurations it does not reproduce."""

from __future__ import annotations

import logging

import mujoco
import numpy as np
import pytest
from robosuite.controllers import controller_factory
from robosuite.controllers.parts.arm.osc import OperationalSpaceController

import viola_envs
from viola_envs import fast_osc
from viola_envs.experts import make_expert
from viola_envs.fast_osc import (
    FastOperationalSpaceController,
    FastSimpleGripController,
    disable_fast_osc,
    enable_fast_osc,
    fast_osc_enabled,
)

TOL = 1e-9
STATE_KEYS = ("ref_pos", "ref_ori_mat", "ref_pos_vel", "ref_ori_vel", "J_pos", "J_ori", "J_full")
STATE_KEYS += ("joint_pos", "joint_vel", "mass_matrix")


@pytest.fixture(scope="module")
def position_envs():
    """(robosuite, fast) Sorting envs with OSC_POSITION."""
    ref = viola_envs.make_task("sorting", camera_obs=False, fast_controller=False)
    fast = viola_envs.make_task("sorting", camera_obs=False)
    assert fast.fast_controller and fast_osc_enabled(fast.env)  # make_task's default
    return ref, fast


@pytest.fixture(scope="module")
def pose_env():
    """A Sorting env with OSC_POSE, fast OSC off (tests switch it on and off)."""
    env = viola_envs.make_task("sorting", camera_obs=False, controller="OSC_POSE", fast_controller=False)
    yield env
    disable_fast_osc(env.env)


def _arm(env) -> OperationalSpaceController:
    return env.env.robots[0].composite_controller.part_controllers["right"]


def _twin(env) -> OperationalSpaceController:
    """A new robosuite OSC on the same sim and config as the env's arm controller (the reference)."""
    robot = env.env.robots[0]
    cfg = dict(robot.part_controller_config["right"])
    twin = controller_factory("right", cfg["type"], cfg)
    assert type(twin) is OperationalSpaceController
    return twin


def _record_episode(env, seed: int, steps: int, rotate: bool = False) -> list[tuple[np.ndarray, np.ndarray]]:
    """(flat state, action) before each control step of a noisy scripted-expert episode (gripper moves)."""
    obs = env.reset(seed=seed)
    expert = make_expert(env, noise=0.3, seed=seed)
    expert.reset()
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        action = expert.act(obs)
        if rotate:
            action[3:6] = rng.uniform(-1, 1, 3)
        out.append((env.get_state(), action))
        obs, *_ = env.step(action)
    return out


def _random_states(env, n: int, seed: int) -> list[np.ndarray]:
    """Flat states with random arm joints (half of them near a joint limit) and random velocities."""
    rng = np.random.default_rng(seed)
    sim = env.env.sim
    robot = env.env.robots[0]
    qpos_idx = np.asarray(robot._ref_joint_pos_indexes)
    qvel_idx = np.asarray(robot._ref_joint_vel_indexes)
    jnt_range = sim.model.jnt_range[robot.joint_indexes]
    base = env.get_state()
    nq = sim.model.nq
    states = []
    for i in range(n):
        s = base.copy()
        lo, hi = jnt_range[:, 0], jnt_range[:, 1]
        q = rng.uniform(lo, hi)
        if i % 2:
            j = rng.integers(len(q))
            q[j] = hi[j] - 1e-4 if rng.random() < 0.5 else lo[j] + 1e-4
        s[1 + qpos_idx] = q
        s[1 + nq + qvel_idx] = rng.normal(0.0, 1.0, len(qvel_idx))
        states.append(s)
    return states


def _compare_torques(env, states, actions, substeps: int = 5, configure=None, perturb=None) -> dict:
    """At each state: the same goal for the env's (fast) arm controller and a robosuite twin, then
    ``substeps`` physics substeps driven by the twin's torques, comparing torques and state each substep."""
    fast = _arm(env)
    twin = _twin(env)
    assert type(fast) is FastOperationalSpaceController
    sim = env.env.sim
    m, d = sim.model._model, sim.data._data
    robot = env.env.robots[0]
    act_idx = robot._ref_actuators_indexes_dict["right"]
    lo, hi = sim.model.actuator_ctrlrange[act_idx].T
    saved = {k: getattr(fast, k) for k in ("uncoupling", "input_ref_frame", "kd")}
    max_diff, max_torque, n_exact, n = 0.0, 0.0, 0, 0
    try:
        for i, (state, action) in enumerate(zip(states, actions)):
            sim.set_state_from_flattened(state)
            sim.forward()
            for c in (fast, twin):
                if configure is not None:
                    configure(c, i)
                c.update_origin(*robot.composite_controller.get_controller_base_pose("right"))
                c.initial_joint = np.array(fast.initial_joint)
                c.new_update = True  # a new state: set_goal updates the controller state
                c.reset_goal()
                c.set_goal(action[: c.control_dim])
            if perturb is not None:
                perturb(fast)
            for _ in range(substeps):
                t_fast = np.array(fast.run_controller())
                got = {k: np.array(getattr(fast, k)) for k in STATE_KEYS}
                t_ref = np.array(twin.run_controller())
                for k in STATE_KEYS:
                    assert np.array_equal(got[k], getattr(twin, k)), k
                assert np.all(np.isfinite(t_ref))
                diff = float(np.max(np.abs(t_fast - t_ref)))
                max_diff = max(max_diff, diff)
                max_torque = max(max_torque, float(np.max(np.abs(t_ref))))
                n_exact += int(np.array_equal(t_fast, t_ref))
                n += 1
                d.ctrl[act_idx] = np.clip(t_ref, lo, hi)
                mujoco.mj_step2(m, d)
                mujoco.mj_step1(m, d)
    finally:
        for k, v in saved.items():
            setattr(fast, k, v)
    return {"max_diff": max_diff, "max_torque": max_torque, "exact": n_exact, "n": n}


def test_torques_match_robosuite_position(position_envs):
    ref, fast = position_envs
    episode = _record_episode(ref, seed=3, steps=70)
    states, actions = [s for s, _ in episode], [a for _, a in episode]
    grip = np.array([s[1 + 7 : 1 + 9] for s in states])
    assert np.ptp(grip[:, 0]) > 0.005, "the episode should open/close the gripper"
    fast.reset(seed=3)
    rng = np.random.default_rng(0)
    extra = _random_states(fast, 20, seed=1)
    states += extra
    actions += [rng.uniform(-1, 1, 4) for _ in extra]

    def configure(c, i):  # also cover uncoupled OSC, the world input frame, a base velocity term
        c.uncoupling = i % 3 != 1
        c.input_ref_frame = "world" if i % 5 == 4 else "base"
        if isinstance(c, FastOperationalSpaceController):
            c._fast_bindings().base_welded = i % 4 != 2

    try:
        res = _compare_torques(fast, states, actions, configure=configure)
    finally:
        _arm(fast)._fast_bindings().base_welded = True
    assert res["max_diff"] <= TOL, res
    assert res["exact"] == res["n"], res  # in fact bitwise identical
    assert res["max_torque"] > 1.0  # non-trivial torques were compared


def test_torques_match_robosuite_pose(pose_env):
    env = pose_env
    episode = _record_episode(env, seed=5, steps=40, rotate=True)
    assert enable_fast_osc(env.env)
    try:
        states = [s for s, _ in episode] + _random_states(env, 10, seed=2)
        rng = np.random.default_rng(1)
        actions = [a for _, a in episode] + [rng.uniform(-1, 1, 7) for _ in range(10)]
        res = _compare_torques(env, states, actions)
        assert res["max_diff"] <= TOL and res["exact"] == res["n"], res
        # the comparison is sensitive: a relative change of 1e-6 in one gain is detected
        perturbed = _compare_torques(
            env, states[:5], actions[:5], perturb=lambda c: setattr(c, "kd", c.kd * 1.000001)
        )
        assert perturbed["max_diff"] > 10 * TOL, perturbed
    finally:
        disable_fast_osc(env.env)


def test_trajectories_identical_position(position_envs):
    ref, fast = position_envs
    rng = np.random.default_rng(7)
    for seed, steps in ((11, 50), (12, 20)):  # the second episode runs after a reset: still fast
        ref.reset(seed=seed)
        fast.reset(seed=seed)
        assert fast_osc_enabled(fast.env) and not fast_osc_enabled(ref.env)
        robot = fast.env.robots[0]
        assert type(robot.composite_controller.part_controllers["right_gripper"]) is FastSimpleGripController
        assert np.array_equal(ref.get_state(), fast.get_state())
        actions = rng.uniform(-1, 1, (steps, 4))
        actions[:, 3] = np.sign(np.sin(np.arange(steps) / 6.0))  # gripper closes and opens
        for t, a in enumerate(actions):
            ref.step(a)
            fast.step(a)
            assert np.array_equal(ref.get_state(), fast.get_state()), f"seed {seed} step {t}"
            assert np.array_equal(ref.env.sim.data.ctrl, fast.env.sim.data.ctrl)


def test_trajectories_identical_pose_and_hard_reset(pose_env):
    env = pose_env
    disable_fast_osc(env.env)
    actions = np.random.default_rng(8).uniform(-1, 1, (30, 7))
    env.reset(seed=21)
    expected = []
    for a in actions:
        env.step(a)
        expected.append(env.get_state())
    assert enable_fast_osc(env.env)
    env.env.hard_reset = True  # robosuite rebuilds the model, the robots and their controllers
    try:
        env.reset(seed=21)
    finally:
        env.env.hard_reset = False
    assert fast_osc_enabled(env.env)
    for t, a in enumerate(actions):
        env.step(a)
        assert np.array_equal(env.get_state(), expected[t]), f"step {t}"
    assert disable_fast_osc(env.env) and not fast_osc_enabled(env.env)
    assert "_pre_action" not in env.env.__dict__ and "control" not in env.env.robots[0].__dict__


def test_unsupported_configurations_fall_back(pose_env, caplog, monkeypatch):
    env = pose_env.env
    disable_fast_osc(env)
    ctrl = _arm(pose_env)
    cases = [
        ("interpolator_pos", object(), "interpolators"),
        ("impedance_mode", "variable", "impedance_mode"),
        ("ref_name", ["a", "b"], "reference sites"),
    ]
    with caplog.at_level(logging.DEBUG, logger="viola_envs.fast_osc"):
        for attr, value, reason in cases:
            old = getattr(ctrl, attr)
            setattr(ctrl, attr, value)
            try:
                caplog.clear()
                assert enable_fast_osc(env) is False
                assert type(_arm(pose_env)) is OperationalSpaceController
                assert "_pre_action" not in env.__dict__ and "_reset_internal" not in env.__dict__
                assert not fast_osc_enabled(env)
                assert reason in caplog.text
            finally:
                setattr(ctrl, attr, old)
        # an env that became unsupported while on: the fast classes are taken back out
        assert enable_fast_osc(env)
        ctrl.impedance_mode = "variable_kp"
        try:
            assert enable_fast_osc(env) is False
            assert type(ctrl) is OperationalSpaceController and "_pre_action" not in env.__dict__
        finally:
            ctrl.impedance_mode = "fixed"
            disable_fast_osc(env)
        monkeypatch.setattr(fast_osc, "SUPPORTED_ROBOSUITE_VERSIONS", ("0.0",))
        assert enable_fast_osc(env) is False and "robosuite" in caplog.text
        assert enable_fast_osc(object()) is False
    assert type(ctrl) is OperationalSpaceController
