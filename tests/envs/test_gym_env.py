"""Gymnasium wrapper: API conformance (gymnasium's own checker), spaces, fixed-scene resets, rendering."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import viola_envs  # registers the ids
from viola_envs.gym_env import ENV_IDS, ViolaGymEnv, register_envs

SIZE = 48


@pytest.fixture(scope="module")
def env():
    env = gymnasium.make("viola_envs/Sorting-v0", image_size=SIZE, gt_boxes=True, render_mode="rgb_array")
    yield env
    env.close()


def test_ids_registered_without_time_limit():
    assert register_envs() == list(ENV_IDS.values())
    for env_id in ENV_IDS.values():
        spec = gymnasium.spec(env_id)
        # the env truncates at its own (variant-dependent) horizon; a TimeLimit would count steps twice
        assert spec.max_episode_steps is None
        assert spec.entry_point == "viola_envs.gym_env:ViolaGymEnv"


def test_check_env_passes():
    env = gymnasium.make("viola_envs/Sorting-v0", image_size=SIZE)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # unbounded proprio boxes are deliberate (as in gymnasium's MuJoCo envs); anything else is a failure
    others = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert not others, others
    env.close()


def test_spaces_and_step(env):
    space = env.observation_space
    assert space["agentview_image"] == gymnasium.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)
    assert space["robot0_joint_pos"].shape == (7,) and space["robot0_joint_pos"].dtype == np.float32
    assert {"gt_boxes", "gt_boxes_valid"} <= set(space.spaces)
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (4,), np.float32)
    obs, info = env.reset(seed=1)
    assert obs in space and info["success"] is False
    assert obs["gt_boxes_valid"].sum() >= 4  # robot + bin + two boxes + bottle are visible
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs in space
    assert (reward, terminated, truncated) == (0.0, False, False)
    reached = info.pop("subgoals")
    assert info == {"success": False, "sim_failure": False, "step": 1}
    assert list(reached) == list(viola_envs.subgoal_names("sorting")) and not any(reached.values())
    np.testing.assert_array_equal(env.render(), obs["agentview_image"])


def test_reset_to_initial_state_is_exact(env):
    env.reset(seed=5)
    for _ in range(3):
        env.step(env.action_space.sample())
    state = env.unwrapped.get_state()
    first, _ = env.reset(options={"initial_state": state})
    env.reset(seed=6)
    second, _ = env.reset(options={"initial_state": state})
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)
    np.testing.assert_array_equal(env.unwrapped.get_state(), state)


def test_no_cameras_and_bad_options():
    env = ViolaGymEnv("stacking", image_size=32, camera_obs=False, render_mode="rgb_array")
    assert "agentview_image" not in env.observation_space.spaces
    env.reset(seed=0)
    assert env.render().shape == (32, 32, 3)  # rendered on demand
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"state": 1})
    env.close()
    env.close()  # closing twice is allowed


@pytest.mark.parametrize(("task", "variant"), [("folding", "canonical"), ("sorting", "rotated")])
def test_bad_names_raise(task, variant):
    with pytest.raises(ValueError, match="valid"):
        ViolaGymEnv(task, variant, image_size=32, camera_obs=False)
