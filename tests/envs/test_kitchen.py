"""Kitchen task: stove/button logic, success rule, placement ranges, distractors, expert smoke run."""

from __future__ import annotations

import numpy as np
import pytest

import viola_envs
from viola_envs.kitchen import SERVING_XY, STOVE_XY
from viola_envs.kitchen_expert import KitchenExpert
from viola_envs.kitchen_objects import BREAD_HALF, POT_HALF, POT_WALL


@pytest.fixture(scope="module")
def env():
    e = viola_envs.make_task("kitchen", camera_obs=False, image_size=32)
    yield e
    e.close()


def _set_free_pose(task, name: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    joint = task.objects[name].joints[0]
    task.sim.data.set_joint_qpos(joint, np.concatenate([pos, quat]))
    task.sim.data.set_joint_qvel(joint, np.zeros(6))


def _table_xy(task, name: str) -> np.ndarray:
    return task.body_pos(name)[:2] - np.array([-0.2, 0.0])


def test_button_switches_stove(env):
    env.reset(seed=0)
    task = env.env
    assert task.hinge_angle < 0 and not task.stove_on and not task.stove_ever_on
    zero = np.zeros(env.action_dim)
    task.set_hinge_angle(0.1)
    for _ in range(60):
        env.step(zero)
    assert task.stove_on and task.stove_ever_on
    assert task.hinge_angle > 0.25, "a lever pushed past 0 must fall onto the +0.3 limit"
    assert np.allclose(task.sim.model.geom_rgba[task._burner_geom][:3], [0.95, 0.25, 0.05])
    task.set_hinge_angle(-0.1)
    for _ in range(60):
        env.step(zero)
    assert not task.stove_on and task.stove_ever_on
    assert task.hinge_angle < -0.25
    # the joint limit is +-0.3 rad
    lo, hi = task.sim.model.jnt_range[task.sim.model.joint_name2id(task.button.hinge_joint)]
    assert np.allclose([lo, hi], [-0.3, 0.3])


def test_ever_on_survives_state_restore(env):
    env.reset(seed=1)
    task = env.env
    task.set_hinge_angle(0.1)
    env.step(np.zeros(env.action_dim))
    task.set_hinge_angle(-0.1)
    state = env.get_state()
    env.reset(seed=2)
    assert not task.stove_ever_on
    env.reset_to(state)
    assert task.stove_ever_on and not task.stove_on


def _goal_configuration(env, ever_on: bool) -> None:
    task = env.env
    top = task.table_top_z
    pot = task.table_to_world(*SERVING_XY, top + POT_HALF[2] + 0.0005)
    _set_free_pose(task, "pot", pot)
    bread = pot + np.array([0.0, 0.0, -POT_HALF[2] + POT_WALL + BREAD_HALF[2] - 0.0005])
    _set_free_pose(task, "bread", bread, (np.cos(-np.pi / 4), 0.0, 0.0, np.sin(-np.pi / 4)))
    task.set_hinge_angle(-0.3)
    task.set_stove_ever_on(ever_on)
    task.sim.forward()


def test_success_rule(env):
    env.reset(seed=3)
    assert not env.env._check_success()
    _goal_configuration(env, ever_on=True)
    task = env.env
    assert task.pot_in_serving_region() and task.bread_touching_pot()
    assert task._check_success()
    # every clause is needed
    _goal_configuration(env, ever_on=False)
    assert not task._check_success()
    _goal_configuration(env, ever_on=True)
    task.set_hinge_angle(0.3)
    assert not task._check_success()
    _goal_configuration(env, ever_on=True)
    _set_free_pose(task, "pot", task.table_to_world(*STOVE_XY, task.table_top_z + 0.04 + POT_HALF[2]))
    task.sim.forward()
    assert not task.pot_in_serving_region() and not task._check_success()


@pytest.mark.parametrize(
    "variant, bread_y, pot_y",
    [
        ("canonical", [(-0.18, -0.12)], (-0.15, -0.13)),
        ("placement", [(-0.20, -0.18), (-0.12, -0.10)], (-0.18, -0.15)),
    ],
)
def test_placement_ranges(variant, bread_y, pot_y):
    env = viola_envs.make_task("kitchen", variant=variant, camera_obs=False, image_size=32)
    try:
        for seed in range(4):
            env.reset(seed=seed)
            task = env.env
            px, py = _table_xy(task, "pot")
            bx, by = _table_xy(task, "bread")
            eps = 1e-3
            assert 0.175 - eps <= px <= 0.18 + eps and pot_y[0] - eps <= py <= pot_y[1] + eps
            assert 0.05 - eps <= bx <= 0.08 + eps
            assert any(lo - eps <= by <= hi + eps for lo, hi in bread_y)
            q = task.body_quat("bread")
            yaw = 2 * np.arctan2(q[3], q[0])
            assert abs(np.angle(np.exp(1j * (yaw + np.pi / 2)))) < 0.02
            qp = task.body_quat("pot")
            assert abs(2 * np.arctan2(qp[3], qp[0])) <= 0.1 + 1e-3
    finally:
        env.close()


def test_distractor_adds_four_cubes():
    env = viola_envs.make_task("kitchen", variant="distractor", camera_obs=False, image_size=32)
    try:
        env.reset(seed=0)
        poses = env.object_poses()
        cubes = [n for n in poses if n.startswith("cube")]
        assert len(cubes) == 4
        for n in cubes:
            x, y = _table_xy(env.env, n)
            in_a = 0.40 - 1e-3 <= x <= 0.46 + 1e-3 and 0.05 - 1e-3 <= y <= 0.24 + 1e-3
            in_b = 0.35 - 1e-3 <= x <= 0.46 + 1e-3 and 0.20 - 1e-3 <= y <= 0.24 + 1e-3
            assert in_a or in_b
    finally:
        env.close()
    canonical = viola_envs.make_task("kitchen", camera_obs=False, image_size=32)
    try:
        canonical.reset(seed=0)
        assert not any(n.startswith("cube") for n in canonical.object_poses())
    finally:
        canonical.close()


def test_expert_puts_bread_in_pot(env):
    obs = env.reset(seed=0)
    expert = KitchenExpert(env, noise=0.05, seed=0)
    for _ in range(260):
        action = expert.act(obs)
        assert action.shape == (env.action_dim,) and np.all(np.abs(action) <= 1.0)
        obs, *_ = env.step(action)
        if expert._phase >= 1:
            break
    assert env.env.bread_in_pot()
    assert expert._phase >= 1, "the expert did not finish its first sub-goal (bread in the pot)"


@pytest.mark.slow
@pytest.mark.parametrize("variant, target", [("canonical", 0.95), ("placement", 0.90), ("distractor", 0.90)])
def test_expert_success_rate(variant, target):
    env = viola_envs.make_task("kitchen", variant=variant, camera_obs=False, image_size=32)
    try:
        successes = 0
        for seed in range(50):
            obs = env.reset(seed=seed)
            expert = KitchenExpert(env, noise=0.1, seed=seed)
            for _ in range(env.horizon):
                obs, _, terminated, truncated, _ = env.step(expert.act(obs))
                if terminated or truncated:
                    break
            successes += bool(terminated)
        assert successes / 50 >= target
    finally:
        env.close()


def test_expert_puts_fallen_bread_back(env):
    """Bread that is out of the pot after phase 0 sends the expert back to phase 0, then on to where it was."""
    obs = env.reset(seed=4)
    task = env.env
    expert = KitchenExpert(env, noise=0.0, seed=0)
    expert._phase, expert._tries = 2, 0  # as if the stove were about to be switched on
    assert not task.bread_in_pot()
    expert.act(obs)
    assert expert.phase == 0 and expert._resume == 2
    # bread back in the pot: the finished re-placement resumes phase 2
    pot = task.body_pos("pot")
    bread = pot + np.array([0.0, 0.0, -POT_HALF[2] + POT_WALL + BREAD_HALF[2] - 0.0005])
    _set_free_pose(task, "bread", bread, (np.cos(-np.pi / 4), 0.0, 0.0, np.sin(-np.pi / 4)))
    task.sim.forward()
    assert task.bread_in_pot()
    expert._plan = []
    expert.act(obs)
    assert expert.phase == 2 and expert._resume is None and expert.gave_up is None
