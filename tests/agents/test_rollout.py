"""evaluate_policy: the paper's protocol (5 zero-motion steps, gripper open), fixed scenes, batching."""

from __future__ import annotations

import numpy as np
import pytest

from viola_rl.evaluation.rollout import evaluate_policy, write_video


class FakeEnv:
    """Succeeds after ``succeed_after`` policy steps when the scene index is even; records actions."""

    action_dim, horizon, variant = 4, 50, "canonical"

    def __init__(self, succeed_after: int = 3):
        self.succeed_after, self.actions, self.resets = succeed_after, [], []

    def _obs(self):
        return {
            "agentview_image": np.full((8, 8, 3), self.t, np.uint8),
            "robot0_joint_pos": np.zeros(7),
            "robot0_gripper_qpos": np.zeros(2),
        }

    def reset(self, seed=None, initial_state=None, episode_index=None):
        self.scene = int(initial_state[0]) if initial_state is not None else -1
        self.resets.append(self.scene)
        self.t = 0
        return self._obs()

    def step(self, action):
        self.actions.append(np.asarray(action))
        self.t += 1
        policy_steps = self.t - 5
        success = self.scene % 2 == 0 and policy_steps >= self.succeed_after
        return self._obs(), float(success), success, False, {"success": success}


class FakePolicy:
    def __init__(self):
        self.calls = []

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        self.calls.append((obs["agentview_image"].shape[0], np.asarray(episode_start).copy()))
        return np.full((obs["agentview_image"].shape[0], 4), 0.5, np.float32), state


def test_protocol_and_fixed_scenes(tmp_path):
    env, policy = FakeEnv(), FakePolicy()
    scenes = np.arange(4, dtype=np.float64)[:, None].repeat(3, 1)  # scene i has state [i, i, i]
    result = evaluate_policy(policy, env, 4, initial_states=scenes, horizon=10, video_path=tmp_path / "v.mp4")
    assert env.resets == [0, 1, 2, 3]
    assert result.successes == [True, False, True, False]
    assert result.success_rate == 0.5
    assert result.episode_lengths == [3, 10, 3, 10]  # warm-up steps not counted; failures run to the horizon
    first = np.stack(env.actions[:5])
    np.testing.assert_array_equal(first, np.tile([0.0, 0.0, 0.0, -1.0], (5, 1)))  # zero motion, gripper open
    assert np.allclose(env.actions[5], 0.5)
    assert policy.calls[0][1].tolist() == [True] and policy.calls[1][1].tolist() == [False]
    assert (tmp_path / "v.mp4").stat().st_size > 0


def test_lock_step_batches_envs():
    envs, policy = [FakeEnv(), FakeEnv()], FakePolicy()
    scenes = np.array([[0.0], [2.0], [1.0]])
    result = evaluate_policy(policy, envs, 3, initial_states=scenes, horizon=6)
    assert result.successes == [True, True, False]
    assert {n for n, _ in policy.calls} == {2}  # one predict per step for both envs


def test_rejects_non_env():
    with pytest.raises(TypeError, match="TaskEnv"):
        evaluate_policy(FakePolicy(), object(), 1)


def test_write_gif_and_chw(tmp_path):
    frames = [np.zeros((3, 8, 8), np.uint8) + i for i in range(3)]
    pytest.importorskip("PIL")
    assert write_video(frames, tmp_path / "a.gif").exists()


@pytest.mark.slow
def test_viola_in_the_real_sorting_env(tmp_path):
    """VIOLA.predict on real robosuite observations (HWC numpy), proposals from a given module (~25 s)."""
    import torch

    import viola_envs
    from viola_rl.agents.imitation import ImitationAgent

    torch.set_num_threads(1)
    env = viola_envs.make_task("sorting", image_size=32, horizon=8)
    boxes = torch.tensor([[0.0, 0.0, 16.0, 16.0]]).repeat(4, 1)
    agent = ImitationAgent(
        env, None, "quick", logger=None, proposal_module=lambda td: boxes.expand(td.shape[0], 4, 4)
    )
    seen = []
    predict = agent.predict
    agent.predict = lambda *a, **k: seen.append(predict(*a, **k)) or seen[-1]
    try:
        result = evaluate_policy(
            agent, env, 2, initial_states=np.stack([env.reset(seed=s) and env.get_state() for s in (1, 2)])
        )
    finally:
        env.close()
    # the env's horizon counts every env step, the 5 warm-up steps included: 8 - 5 policy steps
    assert result.n_episodes == 2 and result.episode_lengths == [3, 3]
    # each episode's sub-goals by the task's names; 3 random-weight steps lift nothing
    assert result.subgoals == [dict.fromkeys(viola_envs.subgoal_names("sorting"), False)] * 2
    lengths = [state.length.item() for _, state in seen]
    assert lengths == [1, 2, 3, 1, 2, 3]  # a fresh history per episode, capped at T = 3
