"""TorchRL env: spec conformance, collectors (single, multi-process, ParallelEnv), fixed scenes, seeding."""

from __future__ import annotations

import functools
import importlib.util

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import Compose, ParallelEnv, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from viola_envs import initial_states
from viola_rl.envs import DEFAULT_PROPRIO_KEYS, ViolaEnv, make_env

SIZE = 32
TASKS = ["sorting", "stacking"] + (["kitchen"] if importlib.util.find_spec("viola_envs.kitchen") else [])


@pytest.fixture(scope="module")
def env():
    env = make_env("sorting", image_size=SIZE, gt_boxes=True, seed=0)
    yield env
    env.close()


def test_specs_and_keys(env):
    check_env_specs(env)
    check_env_specs(TransformedEnv(env, Compose(StepCounter(), RewardSum())))
    obs = env.observation_spec
    for key in ("agentview_image", "robot0_eye_in_hand_image"):
        assert obs[key].shape == (3, SIZE, SIZE) and obs[key].dtype == torch.uint8
    for key in DEFAULT_PROPRIO_KEYS:
        assert obs[key].dtype == torch.float32
    assert obs["gt_boxes"].shape[-1] == 4 and obs["gt_boxes_valid"].dtype == torch.bool
    assert env.action_spec.shape == (4,) and env.action_spec.dtype == torch.float32
    assert (env.action_spec.space.low == -1).all() and (env.action_spec.space.high == 1).all()
    assert set(env.done_keys) == {"done", "terminated", "truncated"}
    for key in ("success", "sim_failure"):
        assert obs[key].shape == (1,) and obs[key].dtype == torch.bool


def test_reset_to_initial_state_from_tensordict(env):
    scenes = initial_states.load("sorting", "canonical", env=env.task_env)
    state = torch.from_numpy(scenes.states[1, 4])
    first = env.reset(TensorDict({"initial_state": state, "episode_index": torch.tensor(4)}, []))
    np.testing.assert_array_equal(env.task_env.get_state(), scenes.states[1, 4])
    env.rollout(3)
    second = env.reset(TensorDict({"initial_state": state}, []), set_state=True)
    for key in env.observation_spec.keys():
        torch.testing.assert_close(first[key], second[key], rtol=0, atol=0, msg=key)
    with pytest.raises(ValueError, match="initial_state"):
        env.reset(TensorDict({}, []), set_state=True)


def test_construction_time_initial_states_in_order(env):
    scenes = initial_states.load("sorting", "canonical", check_model=False).run(0)
    fixed = ViolaEnv(env.task_env, initial_states=scenes.states[:, :2])  # shares the module's TaskEnv
    seen = []
    for _ in range(3):
        fixed.reset()
        seen.append(fixed.task_env.get_state())
    np.testing.assert_array_equal(np.stack(seen), scenes.states[0, [0, 1, 0]])


def test_seeding_and_horizon_truncation():
    a = make_env("stacking", image_size=SIZE, camera_obs=False, seed=3, horizon=4)
    first = a.reset()["robot0_joint_pos"]
    a.set_seed(3)
    torch.testing.assert_close(a.reset()["robot0_joint_pos"], first, rtol=0, atol=0)
    a.set_seed(4)
    assert not torch.equal(a.reset()["robot0_joint_pos"], first)
    rollout = a.rollout(10, break_when_any_done=True)
    assert rollout.shape == (4,)
    assert rollout["next", "truncated"][-1].item() and not rollout["next", "terminated"].any()
    assert rollout["next", "done"].sum() == 1
    a.close()
    a.close()  # idempotent


@pytest.mark.parametrize("task", TASKS)
def test_collector_runs_real_steps(task):
    env = TransformedEnv(make_env(task, image_size=SIZE, seed=0), StepCounter())
    collector = Collector(env, policy=None, frames_per_batch=6, total_frames=12)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    batch = batches[-1]
    assert batch["next", "agentview_image"].shape == (6, 3, SIZE, SIZE)
    assert batch["next", "step_count"][-1].item() == 12  # no reset happened: 12 consecutive sim steps
    # the arm moved: random actions change the joint positions
    assert not torch.allclose(batch["robot0_joint_pos"][0], batch["next", "robot0_joint_pos"][-1])


@pytest.mark.slow  # two worker processes each build a robosuite env: 30 s to minutes on a shared 2-core machine
def test_parallel_env_and_multisync_collector():
    fn = functools.partial(make_env, "sorting", image_size=SIZE)
    penv = ParallelEnv(2, fn)
    penv.set_seed(0)
    rollout = penv.rollout(3)
    assert rollout.shape == (2, 3) and rollout["next", "agentview_image"].dtype == torch.uint8
    # different workers, different scenes
    assert not torch.equal(rollout["robot0_joint_pos"][0, 0], rollout["robot0_joint_pos"][1, 0])
    penv.close()
    collector = MultiSyncCollector([fn, fn], policy=None, frames_per_batch=8, total_frames=8)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.numel() == 8 and batch["next", "robot0_eye_in_hand_image"].shape[-3:] == (3, SIZE, SIZE)


@pytest.mark.parametrize(("task", "variant"), [("folding", "canonical"), ("sorting", "rotated")])
def test_bad_names_raise(task, variant):
    with pytest.raises(ValueError, match="valid"):
        make_env(task, variant, image_size=SIZE)


def test_bad_proprio_key_raises(env):
    with pytest.raises(KeyError, match="robot0_joint_pos"):
        ViolaEnv(env.task_env, proprio_keys=("joint_angles",))


def test_warmup_steps_run_after_every_reset_and_keep_the_policy_horizon():
    """The evaluation protocol's warm-up inside the env (the online collectors use it): after each reset the
    task has already taken ``warmup_steps`` zero-motion, gripper-open steps, and ``horizon`` policy steps
    remain before truncation."""
    env = make_env("sorting", image_size=SIZE, camera_obs=False, seed=3, horizon=4, warmup_steps=3)
    td = env.reset()
    assert env.task_env._step == 3 and env.horizon == 7
    open_fingers = float(td["robot0_gripper_qpos"][0] - td["robot0_gripper_qpos"][1])
    cold = make_env("sorting", image_size=SIZE, camera_obs=False, seed=3, horizon=4)
    cold_td = cold.reset()
    assert cold.task_env._step == 0
    assert open_fingers > float(cold_td["robot0_gripper_qpos"][0] - cold_td["robot0_gripper_qpos"][1])
    truncated = []
    for _ in range(4):
        td = env.step(td.set("action", torch.zeros(4)))["next"]
        truncated.append(bool(td["truncated"]))
    assert truncated == [False, False, False, True]
    env.reset()
    assert env.task_env._step == 3  # again after the next reset
    with pytest.raises(ValueError, match="warmup_steps"):
        make_env("sorting", image_size=SIZE, camera_obs=False, warmup_steps=-1)
    env.close()
    cold.close()


def test_subgoals_key_is_opt_in_and_reports_what_the_episode_reached():
    from tests.envs.scene_edit import teleport

    plain = make_env("stacking", image_size=SIZE, camera_obs=False, seed=0, horizon=5)
    try:
        assert "subgoals" not in plain.observation_spec.keys()  # stored roll-outs keep their keys
    finally:
        plain.close()
    env = make_env("stacking", image_size=SIZE, camera_obs=False, seed=0, horizon=5, subgoals=True)
    try:
        check_env_specs(env)
        names = env.subgoal_names
        assert env.observation_spec["subgoals"].shape == (len(names),) and len(names) == 6
        td = env.reset()
        assert not td["subgoals"].any()
        task = env.task_env
        pos, quat = task.object_poses()["base_butter"]
        lift = task.env.objects["base_butter"].size[2] + task.env.objects["top_butter"].size[2] - 0.0005
        teleport(task, "top_butter", pos + np.array([0.0, 0.0, lift]), quat)
        td = env.step(td.set("action", torch.tensor([0.0, 0.0, 0.0, -1.0])))
        reached = dict(zip(names, td["next", "subgoals"].tolist()))
        assert reached["top_butter_on_base"] and not reached["top_cream_cheese_on_base"]
    finally:
        env.close()
