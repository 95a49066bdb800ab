"""The episodes in flight at a checkpoint go on after a resume as if collection never stopped: the same buffers,
counters, curve, optimiser states and weights as one uninterrupted run, with the in-process collector and with
worker processes. A fast deterministic stand-in task (``stand_in.py``) replaces the simulator here; the kill -9
test of ``viola-rl finetune`` on the real env is ``tests/reliability/test_kill.py -k finetune``."""

from __future__ import annotations

import pytest
import torch

from tests.online.stand_in import stand_in_env
from tests.online.tiny import ONLINE, tiny_bc
from tests.reliability.kill_harness import assert_same
from viola_rl.agents.online import OnlineFinetuner, common
from viola_rl.agents.online.checkpoint import FORMAT, FORMAT_V2
from viola_rl.agents.online.resume import ResumeError


@pytest.fixture
def stand_in(monkeypatch):
    monkeypatch.setattr(common, "make_collector_env", stand_in_env)


def _state(ft: OnlineFinetuner) -> dict:
    online, success = ft.replay.online_buffer, ft.success_replay.online_buffer
    return {
        "counters": (ft.frames, ft.updates, ft.episodes),
        "curve": ft.curve,
        "online": online[: len(online)].to_dict() if len(online) else None,
        "success": success[: len(success)].to_dict() if len(success) else None,
        "weights": ft.weights(),
        "optimizers": {k: opt.state_dict() for k, opt in ft.optimizers.items()},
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


def test_a_checkpoint_without_its_envs_resumes_with_fresh_episodes_and_says_so(
    stand_in, demos, tmp_path, caplog
):
    """Ray's checkpoints (and older versions' of worker processes) hold only the count of the steps they drop:
    they load, a resume warns and goes on with fresh episodes, the frames counted."""
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, **ONLINE)
    ft.learn(8, progress_bar=False)
    dropped = len(ft._in_flight["steps"]["action"])
    ft._in_flight = {"dropped_steps": dropped}  # what they wrote
    ft.save(tmp_path / "ck")
    with caplog.at_level("WARNING", logger="viola_rl.agents.online.resume"):
        resumed = OnlineFinetuner.load(tmp_path / "ck").learn(16, progress_bar=False)
    assert f"{dropped} collected steps of unfinished episodes are not replayed" in caplog.text
    assert resumed.frames == 16 and resumed.updates == 8


TWO = {**ONLINE, "num_workers": 2}


@pytest.mark.slow  # ~1 min: three runs of two env worker processes each
def test_the_episodes_in_flight_of_worker_collectors_go_on_after_resume(stand_in, demos, tmp_path):
    """``MultiSyncCollector`` (the default ``num_workers=2``): each worker's env, token window and RNGs go into the
    checkpoint and come back in the new workers, so the resumed run equals the uninterrupted one."""
    reference = OnlineFinetuner(tiny_bc(), dataset=demos, **TWO).learn(32, progress_bar=False)
    # batches of 4 steps per worker, horizon 10: at frame 24 each worker is 2 steps into its second episode
    # (or more, after an earlier success)
    first = OnlineFinetuner(tiny_bc(), dataset=demos, **TWO)
    first.learn(24, progress_bar=False, checkpoint_dir=tmp_path / "ck", checkpoint_every=8)
    resumed = OnlineFinetuner.load(tmp_path / "ck").learn(32, progress_bar=False)
    assert_same(_state(resumed), _state(reference))
    assert_same(resumed._in_flight, reference._in_flight)  # and the episodes a longer run would go on with
    assert reference.episodes >= 2
    workers = torch.load(tmp_path / "ck" / "online.pt", weights_only=True)["collection"]["workers"]
    in_flight = [0 if w["steps"] is None else len(w["steps"]["action"]) for w in workers]
    assert len(workers) == 2 and 0 < sum(in_flight) == 24 - len(first.replay.online_buffer)
    assert workers[0]["history"][0].shape[0] == 1 and not torch.equal(workers[0]["rng"]["torch"],
                                                                      workers[1]["rng"]["torch"])  # fmt: skip


@pytest.mark.slow  # ~25 s: two env worker processes, then the in-process collector
def test_a_worker_checkpoint_resumed_with_another_collector_starts_afresh_and_says_so(
    stand_in, demos, tmp_path, caplog
):
    """Worker processes' episodes go on only in as many workers: with the in-process collector a resume warns
    and starts fresh episodes (the frames stay counted)."""
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, **TWO)
    ft.learn(16, progress_bar=False, checkpoint_dir=tmp_path / "ck", checkpoint_every=8)
    dropped = sum(len(w["steps"]["action"]) for w in ft._in_flight["workers"] if w["steps"] is not None)
    assert 0 < dropped == 16 - len(ft.replay.online_buffer)
    with caplog.at_level("WARNING", logger="viola_rl.agents.online.resume"):
        resumed = OnlineFinetuner.load(tmp_path / "ck", num_workers=1).learn(24, progress_bar=False)
    assert (
        f"episodes in flight ({dropped} steps, of 2 collector worker processes) are not continued"
        in caplog.text
    )
    assert "resume with num_workers=2" in caplog.text
    assert resumed.frames == 24 and resumed.updates == 12
