"""An episode in flight at a checkpoint goes on after a resume as if collection never stopped: the same buffers,
counters, curve and weights as one uninterrupted run (the in-process collector). A fast deterministic stand-in
task replaces the simulator here (building a Sorting env takes seconds); the kill -9 test of ``viola-rl
finetune`` on the real env is ``tests/reliability/test_kill.py -k finetune``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.online.tiny import ONLINE, tiny_bc
from tests.reliability.kill_harness import assert_same
from viola_rl.agents.online import OnlineFinetuner, common
from viola_rl.agents.online.checkpoint import FORMAT, FORMAT_V2
from viola_rl.agents.online.resume import ResumeError


class ChaoticTask:
    """The :class:`viola_envs.core.TaskEnv` interface ViolaEnv reads, deterministic given the seed and actions
    (as the real tasks are): a state that each action moves, images and proprioception read from it."""

    task, action_dim = "stand_in", 4

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self._w = np.random.default_rng(123).normal(size=(9, 13)) * 0.7

    def reset(self, seed=None, initial_state=None, episode_index=None) -> dict:
        self._x, self._t = np.random.default_rng(seed).normal(size=9), 0
        return self._obs()

    def step(self, action) -> tuple:
        self._x = np.tanh(self._w @ np.concatenate([self._x, np.asarray(action, dtype=np.float64)]))
        self._t += 1
        success = bool(self._x[0] > 0.95 and self._x[1] < -0.5)
        return self._obs(), float(success), success, self._t >= self.horizon and not success, {}

    def _obs(self) -> dict:
        grid = np.outer(self._x, self._x)[:, :, None] * np.arange(1, 4)
        image = ((np.tile(grid, (4, 4, 1))[:32, :32] + 3) * 40).astype(np.uint8)
        return {"agentview_image": image, "robot0_eye_in_hand_image": image[::-1].copy(),
                "robot0_joint_pos": self._x[:7].copy(), "robot0_gripper_qpos": self._x[7:].copy()}  # fmt: skip

    def close(self) -> None:
        pass


def _stand_in_env(task, variant, image_size, horizon, seed, proprio_keys, *args):  # noqa: ANN001
    from torchrl.envs import InitTracker, TransformedEnv

    from viola_rl.envs import ViolaEnv

    return TransformedEnv(ViolaEnv(ChaoticTask(horizon), proprio_keys=proprio_keys, seed=seed), InitTracker())


@pytest.fixture
def stand_in(monkeypatch):
    monkeypatch.setattr(common, "make_collector_env", _stand_in_env)


def _state(ft: OnlineFinetuner) -> dict:
    online, success = ft.replay.online_buffer, ft.success_replay.online_buffer
    return {
        "counters": (ft.frames, ft.updates, ft.episodes),
        "curve": ft.curve,
        "online": online[: len(online)].to_dict() if len(online) else None,
        "success": success[: len(success)].to_dict() if len(success) else None,
        "weights": ft.weights(),
    }


def test_an_episode_in_flight_at_a_checkpoint_goes_on_after_resume(stand_in, demos, tmp_path):
    reference = OnlineFinetuner(tiny_bc(), dataset=demos, **ONLINE).learn(32, progress_bar=False)
    # batches of 8, horizon 10: the checkpoint at frame 24 is taken 7 steps into an episode (saved with them)
    first = OnlineFinetuner(tiny_bc(), dataset=demos, **ONLINE)
    first.learn(24, progress_bar=False, checkpoint_dir=tmp_path / "ck", checkpoint_every=8)
    in_flight = len(first._in_flight["steps"]["action"])
    assert 0 < in_flight < 10 and first.frames == 24 and len(first.replay.online_buffer) == 24 - in_flight
    resumed = OnlineFinetuner.load(tmp_path / "ck").learn(32, progress_bar=False)
    assert reference.episodes >= 3 and len(reference.success_replay.online_buffer)  # a success among them
    assert_same(_state(resumed), _state(reference))
    assert_same(resumed._in_flight, reference._in_flight)  # and the episode a longer run would go on with
    # in one process too: learn() keeps the episode it stopped in, and the next learn() goes on with it
    first.learn(32, progress_bar=False)
    assert_same(_state(first), _state(reference))


def test_a_replay_that_does_not_reach_the_stored_observation_is_refused(stand_in, demos, tmp_path):
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, **ONLINE)
    ft.learn(8, progress_bar=False)
    ft._in_flight["observation"]["robot0_joint_pos"][0] += 1e-3  # as another simulator build would play it
    with pytest.raises(ResumeError, match="robot0_joint_pos.*differs from the stored one"):
        ft.learn(16, progress_bar=False)


def test_a_format_2_checkpoint_loads_without_an_episode_in_flight(demos, tmp_path):
    """Format 2 (before ``collection``) loads as before: the same weights, no episode to continue."""
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, **ONLINE)
    ft.load_demos()
    ft.save(tmp_path / "ck")
    state = torch.load(tmp_path / "ck" / "online.pt", weights_only=True)
    assert state["format"] == FORMAT and state["collection"] is None
    del state["collection"]
    torch.save({**state, "format": FORMAT_V2}, tmp_path / "ck" / "online.pt")
    again = OnlineFinetuner.load(tmp_path / "ck")
    assert again._in_flight is None and again.frames == 0 and len(again.demo_buffer) == len(ft.demo_buffer)
    assert_same(again.weights(), ft.weights())


@pytest.mark.slow  # ~40 s: two env worker processes
def test_worker_collectors_start_afresh_after_a_resume_and_say_so(stand_in, demos, tmp_path, caplog):
    """Worker processes hold their envs: the checkpoint records the steps it drops, a resume warns and goes on."""
    two = {**ONLINE, "num_workers": 2}
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, **two)
    ft.learn(16, progress_bar=False, checkpoint_dir=tmp_path / "ck", checkpoint_every=8)
    dropped = ft._in_flight["dropped_steps"]
    assert set(ft._in_flight) == {"dropped_steps"} and 0 < dropped == 16 - len(ft.replay.online_buffer)
    with caplog.at_level("WARNING", logger="viola_rl.agents.online.resume"):
        resumed = OnlineFinetuner.load(tmp_path / "ck").learn(24, progress_bar=False)
    assert f"{dropped} collected steps of unfinished episodes are not replayed" in caplog.text
    assert resumed.frames == 24 and resumed.updates == 12
