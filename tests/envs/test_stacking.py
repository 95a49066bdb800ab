"""Stacking's success check: each clause failing alone fails it (boxes posed directly in the sim)."""

from __future__ import annotations

import numpy as np
import pytest

import viola_envs
from tests.envs.scene_edit import teleport
from viola_envs.experts import CLOSED, OPEN, Waypoint, WaypointFollower
from viola_envs.stacking import PAIRS, TARGET_REGION_CENTER, TARGET_REGION_SIZE

KINDS = ("cream_cheese", "butter")


@pytest.fixture(scope="module")
def env():
    e = viola_envs.make_task("stacking", camera_obs=False)
    yield e
    e.close()


def half_z(env, name: str) -> float:
    return float(env.env.objects[name].size[2])


def stack(env, top: str, base: str, dxy=(0.0, 0.0), dz: float = -0.0005) -> None:
    """``top`` set down on ``base`` (same yaw), its centre ``dxy`` off, its bottom ``dz`` above the base's top
    face (negative: a sliver of overlap, so MuJoCo reports the contact)."""
    pos, quat = env.object_poses()[base]
    offset = [dxy[0], dxy[1], half_z(env, base) + half_z(env, top) + dz]
    teleport(env, top, pos + offset, quat)


def move_base(env, base: str, table_xy) -> None:
    pos, quat = env.object_poses()[base]
    teleport(env, base, env.env.table_to_world(*table_xy, pos[2]), quat)


def stack_both(env) -> None:
    for kind in KINDS:
        stack(env, f"top_{kind}", f"base_{kind}", dxy=(0.01, 0.0))


def raw_step(env, action) -> dict:
    """One step of the robosuite env itself (no episode end at success, unlike `TaskEnv.step`)."""
    obs, *_ = env.env.step(np.asarray(action, dtype=np.float64))
    env.env.sim.forward()
    return obs


def settle(env, steps: int = 3, gripper: float = OPEN) -> None:
    for _ in range(steps):
        raw_step(env, [0.0, 0.0, 0.0, gripper])


def test_full_success(env):
    env.reset(seed=0)
    assert not env.is_success()
    stack_both(env)
    assert env.is_success()
    settle(env)  # physics keeps it
    assert env.is_success()
    _, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, 0.0, OPEN]))
    assert reward == 1.0 and terminated and not truncated and info["success"]


def touching(env, a: str, b: str) -> bool:
    return bool(env.env.check_contact(env.env.objects[a], env.env.objects[b]))


def other_pair_ok(env) -> bool:
    """The cream-cheese pair is stacked, so only the butter pair's clause under test fails the check."""
    return env.env.pair_stacked("top_cream_cheese", "base_cream_cheese")


def test_top_beside_its_base_fails(env):
    env.reset(seed=0)
    stack_both(env)
    pos, quat = env.object_poses()["base_butter"]
    width = 2 * float(env.env.objects["base_butter"].size[1])
    # on the table, side by side with its base and touching it, inside the region, not held
    dz = half_z(env, "top_butter") - half_z(env, "base_butter")
    teleport(env, "top_butter", pos + [0.0, width - 0.0005, dz], quat)
    assert touching(env, "top_butter", "base_butter") and env.env.in_target_region("top_butter")
    assert other_pair_ok(env) and not env.is_success()


def test_top_off_centre_fails(env):
    env.reset(seed=0)
    stack_both(env)
    stack(env, "top_butter", "base_butter", dxy=(0.04, 0.0))  # on its base and touching, 4 cm off in xy
    assert touching(env, "top_butter", "base_butter")
    assert other_pair_ok(env) and not env.is_success()


def test_top_not_touching_base_fails(env):
    env.reset(seed=0)
    stack_both(env)
    stack(env, "top_butter", "base_butter", dz=0.005)  # 5 mm above its base: close enough, but no contact
    assert not touching(env, "top_butter", "base_butter")
    assert other_pair_ok(env) and not env.is_success()


def test_base_on_top_fails(env):
    env.reset(seed=0)
    stack_both(env)
    # upside down: the base lies on the top box (centred, touching, in the region, not held)
    base_pos, base_quat = env.object_poses()["base_butter"]
    top_z = env.env.table_top_z + half_z(env, "top_butter")
    base_z = top_z + half_z(env, "top_butter") + half_z(env, "base_butter") - 0.0005
    teleport(env, "base_butter", base_pos + [0.0, 0.0, 0.3])  # out of the way first
    teleport(env, "top_butter", [base_pos[0], base_pos[1], top_z], base_quat)
    teleport(env, "base_butter", [base_pos[0], base_pos[1], base_z], base_quat)
    assert touching(env, "top_butter", "base_butter") and env.env.in_target_region("top_butter")
    assert other_pair_ok(env) and not env.is_success()


def test_wrong_pairing_fails(env):
    env.reset(seed=0)
    stack(env, "top_cream_cheese", "base_butter")
    stack(env, "top_butter", "base_cream_cheese")
    # both tops really rest on a base (of the other type) and are let go inside the region
    assert env.env.pair_stacked("top_cream_cheese", "base_butter")
    assert env.env.pair_stacked("top_butter", "base_cream_cheese")
    assert not any(env.env.pair_stacked(top, base) for top, base in PAIRS)
    assert not env.is_success()
    settle(env)  # still stacked after physics, still not a success
    assert env.env.pair_stacked("top_cream_cheese", "base_butter") and not env.is_success()


def test_held_top_fails_until_released(env):
    env.reset(seed=0)
    stack_both(env)
    obs = raw_step(env, [0.0, 0.0, 0.0, OPEN])
    assert env.is_success()

    def grasp() -> np.ndarray:
        return env.object_poses()["top_butter"][0]

    def above() -> np.ndarray:
        return grasp() + [0.0, 0.0, 0.08]

    # drive the open hand around the stacked top box and close it (a real grasp, no teleporting)
    follower = WaypointFollower(
        [
            Waypoint(above, OPEN, tol=0.01, max_steps=100),
            Waypoint(grasp, OPEN, tol=0.005, hold=2, max_steps=60, gain=10.0),
            Waypoint(grasp, CLOSED, tol=1.0, hold=10, max_steps=20),
        ]
    )
    while not follower.done:
        dxyz, grip = follower.step(np.asarray(obs["robot0_eef_pos"]))
        obs = raw_step(env, np.concatenate([dxyz, [grip]]))
    gripper, top = env.env.robots[0].gripper, env.env.objects["top_butter"]
    assert env.env._check_grasp(gripper=gripper, object_geoms=top)  # robosuite's grasp check sees the grasp
    assert env.env.on_base("top_butter", "base_butter")  # the sub-goal "on its base" holds, held or not
    assert not env.env.pair_stacked("top_butter", "base_butter")
    assert other_pair_ok(env)
    base = env.object_poses()["base_butter"][0]
    assert np.linalg.norm(env.object_poses()["top_butter"][0][:2] - base[:2]) < 0.03
    assert touching(env, "top_butter", "base_butter")  # still resting on its base
    assert not env.is_success()
    settle(env, steps=10, gripper=OPEN)  # let go: the same stack now counts
    assert not env.env._check_grasp(gripper=gripper, object_geoms=top)
    assert env.is_success()


def test_outside_target_region_fails(env):
    cx = TARGET_REGION_CENTER[0]
    outside_x = cx - TARGET_REGION_SIZE[0] / 2 - 0.04  # 4 cm in front of the region, same y
    env.reset(seed=0)
    move_base(env, "base_butter", (outside_x, 0.08))
    stack_both(env)
    assert not env.env.in_target_region("top_butter") and env.env.in_target_region("top_cream_cheese")
    assert touching(env, "top_butter", "base_butter") and other_pair_ok(env)
    assert not env.is_success()
    move_base(env, "base_butter", (cx, 0.08))  # the same stack moved back inside
    stack_both(env)
    assert env.is_success()


def test_only_one_type_stacked_fails(env):
    for kind in KINDS:
        env.reset(seed=0)
        stack(env, f"top_{kind}", f"base_{kind}")
        assert env.env.pair_stacked(f"top_{kind}", f"base_{kind}")
        assert not env.is_success()


def test_subgoals_are_remembered_for_the_episode_and_cleared_by_reset(env):
    """``info["subgoals"]``: on its base and stacked once reached stay reached after the top box is taken away;
    a teleported (never held) box is not "lifted"; the next reset starts with none."""
    env.reset(seed=0)
    assert env.subgoal_names == tuple(f"top_{k}_{s}" for k in KINDS for s in ("lifted", "on_base", "stacked"))
    assert not any(env.subgoals_reached().values())
    stack(env, "top_butter", "base_butter", dxy=(0.01, 0.0))
    _, _, terminated, _, info = env.step(np.array([0.0, 0.0, 0.0, OPEN]))
    assert not terminated  # one pair only
    reached = dict(zip(env.subgoal_names, info["subgoals"].tolist()))
    assert reached["top_butter_on_base"] and reached["top_butter_stacked"]
    assert not reached["top_butter_lifted"], "teleported, never held: not lifted"
    assert not any(reached[f"top_cream_cheese_{s}"] for s in ("lifted", "on_base", "stacked"))
    # taken off its base again: it no longer holds now, but the episode did reach it
    pos, quat = env.object_poses()["top_butter"]
    teleport(env, "top_butter", pos + np.array([-0.1, 0.0, -half_z(env, "base_butter") * 2]), quat)
    _, _, _, _, info = env.step(np.array([0.0, 0.0, 0.0, OPEN]))
    assert not env.env.subgoal_states()[env.subgoal_names.index("top_butter_on_base")]
    assert env.subgoals_reached()["top_butter_on_base"] and env.subgoals_reached()["top_butter_stacked"]
    env.reset(seed=1)
    assert not any(env.subgoals_reached().values())


def test_top_on_base_outside_the_region_is_on_base_but_not_stacked(env):
    env.reset(seed=0)
    move_base(env, "base_butter", (TARGET_REGION_CENTER[0] - TARGET_REGION_SIZE[0] / 2 - 0.04, 0.075))
    stack(env, "top_butter", "base_butter")
    states = dict(zip(env.subgoal_names, env.env.subgoal_states().tolist()))
    assert states["top_butter_on_base"] and not states["top_butter_stacked"]
