"""Scripted experts: primitives, dispatch, and short/full rollouts."""

from __future__ import annotations

import types

import numpy as np
import pytest

import viola_envs
from viola_envs.experts import PickAndPlace, Waypoint, WaypointFollower, make_expert, to_action


def test_to_action_and_dispatch():
    assert np.array_equal(to_action(np.array([0.1, 0.2, 0.3]), 1.0, 4), [0.1, 0.2, 0.3, 1.0])
    assert np.array_equal(to_action(np.array([0.1, 0.2, 0.3]), -1.0, 7), [0.1, 0.2, 0.3, 0, 0, 0, -1.0])
    with pytest.raises(ValueError, match="4-D or 7-D"):
        to_action(np.zeros(3), 1.0, 6)
    with pytest.raises(ValueError, match="no scripted expert"):
        make_expert(types.SimpleNamespace(task="cooking"))


def test_waypoint_follower_reaches_targets():
    pos = np.zeros(3)
    follower = WaypointFollower(
        [
            Waypoint(np.array([0.1, 0.0, 0.0]), -1.0, tol=0.005),
            Waypoint(lambda: np.array([0.1, 0.1, 0.0]), 1.0),
        ],
        gain=5.0,
    )
    grips = []
    for _ in range(200):
        action, grip = follower.step(pos)
        pos = pos + 0.05 * action  # an ideal delta controller
        grips.append(grip)
        if follower.done:
            break
    assert follower.done and np.allclose(pos, [0.1, 0.1, 0.0], atol=0.01)
    assert grips[0] == -1.0 and grips[-1] == 1.0


def test_pick_and_place_retries_failed_grasp():
    obj = np.array([0.0, 0.0, 0.02])
    prim = PickAndPlace(lambda: obj, lambda: np.array([0.2, 0.0, 0.02]), table_z=0.0, max_retries=1)
    eef = np.array([0.0, 0.0, 0.2])
    retries = []
    for _ in range(600):  # the object never moves: the grasp "fails"
        action, _ = prim.step(eef)
        eef = eef + 0.05 * action
        retries.append(prim.retries_left)
        if prim.done:
            break
    assert 0 in retries and prim.done  # retried once, then gave up and finished the place phase


def _rollout(task: str, variant: str, seed: int, controller: str = "OSC_POSITION"):
    env = viola_envs.make_task(task, variant, controller=controller, camera_obs=False)
    try:
        obs = env.reset(seed=seed)
        expert = make_expert(env, noise=0.05, seed=seed)
        expert.reset()
        actions = []
        for _ in range(env.horizon):
            action = expert.act(obs)
            actions.append(action)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        return info, np.array(actions)
    finally:
        env.close()


def test_stacking_expert_episode():
    info, actions = _rollout("stacking", "canonical", seed=0)
    assert info["success"] and not info["sim_failure"]
    assert info["subgoals"].all(), "a solved episode passed every sub-goal, the lifts included"
    assert actions.shape[1] == 4 and np.all(np.abs(actions) <= 1.0)
    assert info["step"] < 500


def test_sorting_expert_lifts_box_osc_pose():
    env = viola_envs.make_task("sorting", controller="OSC_POSE", camera_obs=False)
    try:
        obs = env.reset(seed=1)
        start_z = env.object_poses()["cream_cheese"][0][2]
        expert = make_expert(env, seed=1)
        expert.reset()
        lifted = False
        for _ in range(150):
            action = expert.act(obs)
            assert action.shape == (7,) and np.all(action[3:6] == 0)
            obs, *_ = env.step(action)
            lifted |= env.object_poses()["cream_cheese"][0][2] > start_z + 0.05
        assert lifted
        assert env.subgoals_reached()["cream_cheese_lifted"]
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["sorting", "stacking"])
@pytest.mark.parametrize("variant,target", [("canonical", 0.95), ("placement", 0.90), ("distractor", 0.90)])
def test_expert_success_rate(task, variant, target):
    env = viola_envs.make_task(task, variant, camera_obs=False)
    successes = []
    try:
        for seed in range(50):
            obs = env.reset(seed=seed)
            expert = make_expert(env, noise=0.05, seed=seed)
            expert.reset()
            for _ in range(env.horizon):
                obs, _, terminated, truncated, info = env.step(expert.act(obs))
                if terminated or truncated:
                    break
            successes.append(info["success"])
    finally:
        env.close()
    assert np.mean(successes) >= target
