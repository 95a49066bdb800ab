"""Kitchen task: stove/button logic, the strict success rule and its memory, placement ranges, distractors,
expert smoke run."""

from __future__ import annotations

import numpy as np
import pytest

import viola_envs
from viola_envs import initial_states as ist
from viola_envs.kitchen import SERVING_XY, STOVE_XY
from viola_envs.kitchen_expert import KitchenExpert
from viola_envs.kitchen_objects import BREAD_HALF, POT_HALF, POT_WALL, STOVE_HALF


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


IDENTITY = (1.0, 0.0, 0.0, 0.0)
BREAD_YAW = (np.cos(-np.pi / 4), 0.0, 0.0, np.sin(-np.pi / 4))  # long side along world x, as at reset


def _stove_pot_pos(task) -> np.ndarray:
    return task.table_to_world(*STOVE_XY, task.table_top_z + 2 * STOVE_HALF[2] + POT_HALF[2] + 0.0005)


def _serving_pot_pos(task) -> np.ndarray:
    return task.table_to_world(*SERVING_XY, task.table_top_z + POT_HALF[2] + 0.0005)


def _place(task, pot_pos, bread: str | None = "inside") -> None:
    """Pot (upright, yaw 0) at ``pot_pos``; bread on its floor (``inside``), on the table touching the
    outside of its +x wall (``outside``, for a pot on the table) or left where it is (None)."""
    pot_pos = np.asarray(pot_pos, dtype=np.float64)
    _set_free_pose(task, "pot", pot_pos)
    if bread == "inside":
        pos = pot_pos + np.array([0.0, 0.0, -POT_HALF[2] + POT_WALL + BREAD_HALF[2] - 0.0005])
        _set_free_pose(task, "bread", pos, BREAD_YAW)
    elif bread == "outside":
        x = pot_pos[0] + POT_HALF[0] + BREAD_HALF[0] - 0.0005  # identity quat: bread's x half is 0.015
        _set_free_pose(task, "bread", [x, pot_pos[1], task.table_top_z + BREAD_HALF[2] + 0.0005], IDENTITY)
    task.sim.forward()


def _tick(env, n: int = 3) -> dict:
    """A few zero-action steps (the task's state machine runs once per step); the last info."""
    info = {}
    for _ in range(n):
        _, _, terminated, _, info = env.step(np.zeros(env.action_dim))
        if terminated:
            break
    return info


def _cook(env) -> None:
    """Bread in the pot, pot on the stove, stove on for a step, stove off again: ``cooked`` is set."""
    task = env.env
    _place(task, _stove_pot_pos(task))
    assert task.pot_on_stove() and task.bread_in_pot()
    task.set_hinge_angle(0.1)
    _tick(env)
    assert task.cooked
    task.set_hinge_angle(-0.1)


def test_bread_in_pot_is_geometric(env):
    env.reset(seed=3)
    task = env.env
    pot = _serving_pot_pos(task)
    _place(task, pot, "inside")
    assert task.bread_in_pot() and task.bread_touching_pot()
    _place(task, pot, "outside")
    assert task.bread_touching_pot() and not task.bread_in_pot(), "touching the outside is not in the pot"
    # lying across the rim: centre inside the walls' footprint but above rim + margin
    _set_free_pose(
        task, "bread", pot + np.array([0.0, 0.0, POT_HALF[2] + BREAD_HALF[0]]), (0.5, 0.5, 0.5, 0.5)
    )
    task.sim.forward()
    assert not task.bread_in_pot()
    # under the pot's floor (the pot standing on it)
    _set_free_pose(task, "bread", pot + np.array([0.0, 0.0, -POT_HALF[2] - 0.01]), BREAD_YAW)
    task.sim.forward()
    assert not task.bread_in_pot()
    # the test is in the pot's frame: a tilted pot (being carried) still holds the bread
    tilt = (np.cos(0.13), np.sin(0.13), 0.0, 0.0)  # 15 degrees about x
    lifted = pot + np.array([0.0, 0.0, 0.1])
    _set_free_pose(task, "pot", lifted, tilt)
    task.sim.forward()
    rot = task.sim.data.body_xmat[task._body_ids["pot"]].reshape(3, 3)
    bread = lifted + rot @ np.array([0.0, 0.02, -POT_HALF[2] + POT_WALL + BREAD_HALF[0]])
    _set_free_pose(task, "bread", bread, tilt)
    task.sim.forward()
    assert task.bread_in_pot()


def test_pot_on_stove_needs_the_base_on_the_plate(env):
    env.reset(seed=3)
    task = env.env
    on = _stove_pot_pos(task)
    _place(task, on)
    assert task.pot_on_stove()
    for name, pos in [
        ("held above the plate", on + np.array([0.0, 0.0, 0.03])),
        ("a base corner off the plate", on + np.array([STOVE_HALF[0] - POT_HALF[0] + 0.005, 0.0, 0.0])),
        ("on the table", _serving_pot_pos(task)),
    ]:
        _place(task, pos)
        assert not task.pot_on_stove(), name
    _place(task, on + np.array([STOVE_HALF[0] - POT_HALF[0] - 0.005, 0.0, 0.0]))
    assert task.pot_on_stove(), "the whole base on the plate, near its edge"


def test_success_rule_accepts_the_full_sequence(env):
    env.reset(seed=3)
    task = env.env
    assert not task._check_success() and not task.cooked
    _place(task, _stove_pot_pos(task))
    _tick(env)
    assert not task.cooked, "the stove is off: nothing is cooked"
    task.set_hinge_angle(0.1)
    _tick(env)
    assert task.cooked and task.stove_on
    assert not task.served_hot, "cooking is not serving"
    # served while the stove is still on: served hot, but not yet a success
    _place(task, _serving_pot_pos(task))
    info = _tick(env)
    assert task.pot_in_serving_region() and task.served_hot
    assert not info["success"] and not task._check_success()
    assert task.sim.data.qpos[task._memory_qpos] == 3.0
    # stove off after serving: success at the next step
    task.set_hinge_angle(-0.1)
    info = _tick(env, 1)
    assert info["success"] and task._check_success()
    # every stage was reached but the two lifts (pot and bread were teleported, never held)
    reached = env.subgoals_reached()
    assert [n for n, hit in reached.items() if not hit] == ["bread_lifted", "pot_lifted"]


def test_success_rule_refuses_stove_off_before_serving(env):
    """Bread in the pot, pot on the stove while it is on, stove off, THEN served: the order is wrong."""
    env.reset(seed=3)
    task = env.env
    _cook(env)  # ends with the stove switched off, the pot still on it
    _tick(env)
    assert task.cooked and not task.stove_on and not task.served_hot
    _place(task, _serving_pot_pos(task))
    info = _tick(env)
    assert task.pot_in_serving_region() and task.bread_in_pot() and not task.stove_on
    assert task.original_success(), "the original check lets this through"
    assert not task.served_hot and not info["success"] and not task._check_success()
    assert task.sim.data.qpos[task._memory_qpos] == 2.0
    # switching the stove on again while served, then off, completes the order (served hot, then off)
    task.set_hinge_angle(0.1)
    _tick(env)
    assert task.served_hot and not task._check_success()
    task.set_hinge_angle(-0.1)
    assert _tick(env, 1)["success"]


def test_success_rule_refuses_the_loose_shortcuts(env):
    # 1. bread touching the outside of the pot (cooking done properly before)
    env.reset(seed=3)
    task = env.env
    _cook(env)
    _place(task, _serving_pot_pos(task), "outside")
    assert task.original_success(), "the original check lets this through"
    assert not task._check_success() and not _tick(env)["success"]

    # 2. the pot never on the stove while it was on (stove switched on with the pot on the table)
    env.reset(seed=3)
    _place(task, _serving_pot_pos(task))
    task.set_hinge_angle(0.1)
    _tick(env)
    task.set_hinge_angle(-0.1)
    _tick(env, 1)
    assert task.stove_ever_on and not task.cooked
    assert task.original_success(), "the original check lets this through"
    assert not task._check_success()

    # 3. the pot on the stove while it was on, but the bread put in only afterwards
    env.reset(seed=3)
    _place(task, _stove_pot_pos(task), bread=None)  # the bread stays on the table where it started
    task.set_hinge_angle(0.1)
    _tick(env)
    assert task.stove_on and not task.cooked
    task.set_hinge_angle(-0.1)
    _place(task, _serving_pot_pos(task))
    assert task.original_success(), "the original check lets this through"
    assert not task._check_success() and not _tick(env)["success"]

    # 4. stove still on when served (the original check refuses this one too)
    env.reset(seed=3)
    _cook(env)
    task.set_hinge_angle(0.1)
    _place(task, _serving_pot_pos(task))
    assert not task.original_success() and not task._check_success()
    assert not _tick(env)["success"]


def test_cooked_memory_resets_and_restores(env):
    env.reset(seed=5)
    task = env.env
    _cook(env)
    state = env.get_state()
    assert state[1 + task._memory_qpos] == 2.0, "cooked is in the flat MuJoCo state"
    env.reset(seed=6)
    assert not task.cooked and not task.stove_ever_on
    env.reset_to(state)
    assert task.cooked and task.stove_ever_on
    # a stored evaluation scene starts uncooked, whatever the previous episode did
    scene = ist.load("kitchen", "canonical", env=env).states[0, 0]
    assert scene[1 + task._memory_qpos] == 0.0
    env.reset(initial_state=scene, episode_index=0)
    assert not task.cooked and not task.stove_ever_on
    np.testing.assert_array_equal(env.get_state(), scene)
    # a state from before ``cooked`` existed (memory level 1): was on, not cooked
    old = state.copy()
    old[1 + task._memory_qpos] = 1.0
    env.reset_to(old)
    assert task.stove_ever_on and not task.cooked and not task.served_hot
    # a state from before ``served_hot`` existed (level 2): cooked, not served hot
    env.reset_to(state)
    assert task.cooked and not task.served_hot


def test_served_hot_memory_resets_and_restores(env):
    env.reset(seed=5)
    task = env.env
    _cook(env)  # leaves the stove off
    task.set_hinge_angle(0.1)
    _place(task, _serving_pot_pos(task))
    _tick(env)
    assert task.served_hot and task.stove_on
    state = env.get_state()
    assert state[1 + task._memory_qpos] == 3.0, "served hot is in the flat MuJoCo state"
    env.reset(seed=6)
    assert not task.served_hot and not task.cooked and not task.stove_ever_on
    assert task.sim.data.qpos[task._memory_qpos] == 0.0
    env.reset_to(state)
    assert task.served_hot and task.cooked and task.stove_ever_on
    # restored served hot: turning the stove off now is a success
    task.set_hinge_angle(-0.1)
    assert _tick(env, 1)["success"]
    # the setters keep the implications: clearing cooked clears served hot
    task.set_cooked(False)
    assert not task.served_hot and task.sim.data.qpos[task._memory_qpos] == 1.0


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
    reached = env.subgoals_reached()
    assert reached["bread_lifted"] and reached["bread_in_pot"] and not reached["pot_on_stove"]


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
