"""Parallel resumable evaluation: results file, resume after an interruption (in-process and a real kill)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from viola_rl.evaluation import parallel
from viola_rl.evaluation.engine import WARMUP_STEPS, RandomPolicy
from viola_rl.evaluation.parallel import evaluate_parallel
from viola_rl.evaluation.results import (
    ResultsFile,
    method_label,
    model_record,
    name_subgoals,
    restore_results,
    subgoal_line,
    summarize,
    summary_line,
)

from ._helpers import make_agent

HORIZON = 3


def _episode(variant: str, run: int, episode: int, success: bool) -> dict:
    return {"variant": variant, "run": run, "episode": episode, "success": success, "length": 5}


def test_results_file_cuts_torn_line_and_refuses_other_models(tmp_path):
    path = tmp_path / "r.jsonl"
    rf = ResultsFile(path)
    rf.start({"task": "sorting", "model_sha256": "abc"})
    rf.add(_episode("canonical", 0, 0, True))
    with open(path, "a") as f:
        f.write('{"type": "episode", "variant": "canonical", "ru')  # killed mid-write
    again = ResultsFile(path)
    assert again.done() == {("canonical", 0, 0)}
    assert path.read_text().endswith("\n") and len(path.read_text().splitlines()) == 2
    again.start({"task": "sorting", "model_sha256": "abc"})  # same model: fine
    with pytest.raises(ValueError, match="model_sha256"):
        ResultsFile(path).start({"task": "sorting", "model_sha256": "other"})


def test_results_file_ignores_episodes_another_model_appended(tmp_path, caplog):
    """Two evaluations of different models appending to one path (a folder moved under a running one): the
    other model's episodes neither count nor mark their scenes done."""
    path = tmp_path / "r.jsonl"
    ResultsFile(path).start({"task": "sorting", "model_sha256": "abc"})
    ResultsFile(path).add({**_episode("canonical", 0, 0, True), "model_sha256": "abc"})
    ResultsFile(path).add({**_episode("canonical", 0, 1, True), "model_sha256": "other"})
    with caplog.at_level("WARNING"):
        rf = ResultsFile(path)
    assert rf.done() == {("canonical", 0, 0)}
    assert "1 episode(s) of another model" in caplog.text


def test_results_file_keeps_sampled_and_greedy_episodes_apart(tmp_path):
    """Greedy and sampled actions can score very differently (the cpu Sorting policy: 7 vs 22 of 30 scenes):
    a file started by one mode refuses the other; files from before the header recorded the mode still open."""
    path = tmp_path / "r.jsonl"
    ResultsFile(path).start({"task": "sorting", "model_sha256": "abc", "deterministic": False})
    ResultsFile(path).start({"task": "sorting", "model_sha256": "abc", "deterministic": False})
    with pytest.raises(ValueError, match="deterministic"):
        ResultsFile(path).start({"task": "sorting", "model_sha256": "abc", "deterministic": True})
    old = tmp_path / "old.jsonl"
    ResultsFile(old).start({"task": "sorting", "model_sha256": "abc"})
    ResultsFile(old).start({"task": "sorting", "model_sha256": "abc", "deterministic": True})


def test_summary_is_mean_and_std_over_runs():
    eps = [_episode("canonical", 0, e, e < 3) for e in range(4)] + [
        _episode("canonical", 1, e, e < 1) for e in range(4)
    ]
    eps += [_episode("placement", 0, 0, True)]
    s = summarize(eps)["variants"]
    assert s["canonical"]["runs"] == {"0": 0.75, "1": 0.25}
    assert s["canonical"]["success_mean"] == pytest.approx(0.5)
    assert s["canonical"]["success_std"] == pytest.approx(0.25)
    assert s["placement"]["success_mean"] == 1.0 and s["placement"]["success_std"] == 0.0
    # the console line: mean +- std over several runs; one run's rate alone (no spread of zero)
    assert summary_line(s["canonical"]) == "success 50.0 +- 25.0 % over 2 runs, 8 episodes"
    assert summary_line(s["placement"]) == "success 100.0 % (1 run, 1 episode)"


def test_summary_counts_subgoals_over_the_episodes_that_record_them():
    names = ("a_lifted", "a_in_bin")
    eps = [name_subgoals({**_episode("canonical", 0, e, e == 0), "subgoals": [e < 3, e < 1]}, names)
           for e in range(4)]  # fmt: skip
    eps.append(_episode("canonical", 0, 4, False))  # evaluated before sub-goals were recorded
    s = summarize(eps)["variants"]["canonical"]
    assert s["subgoals"] == {"a_lifted": 0.75, "a_in_bin": 0.25} and s["subgoal_episodes"] == 4
    assert subgoal_line(s) == "reached (4 episodes): a_lifted 75 %, a_in_bin 25 %"
    assert "subgoals" not in summarize([_episode("canonical", 0, 0, True)])["variants"]["canonical"]
    with pytest.raises(ValueError, match="reports 1 sub-goals, but the task names 2"):
        name_subgoals({"subgoals": [True]}, names)


def test_method_labels_and_record(tmp_path):
    assert method_label("bc_rnn", {}) == "BC-RNN"
    assert method_label("viola", {"temporal_code": False, "random_erasing": False}) == (
        "VIOLA -temporal_code -random_erasing"
    )
    rec = model_record(make_agent(None, tmp_path, "bc"))
    assert (
        rec["method"] == "BC" and rec["ablation"]["random_erasing"] is False
    )  # BC is trained without erasing
    rec = model_record(make_agent(None, tmp_path, "viola", region_position=False))
    assert rec["ablation"] == {"temporal_window": True, "temporal_code": True, "region_visual": True,
                               "region_position": False, "random_erasing": True}  # fmt: skip
    assert rec["method"] == "VIOLA -region_position"


class _Interrupt(Exception):
    pass


def test_interrupted_evaluation_resumes_without_loss_or_duplicates(tmp_path, monkeypatch):
    agent = make_agent(None, tmp_path)
    path = tmp_path / "res.jsonl"
    original_add = ResultsFile.add
    calls = {"n": 0}

    def add_then_die(self, record):
        original_add(self, record)
        calls["n"] += 1
        if calls["n"] == 2:
            raise _Interrupt

    monkeypatch.setattr(ResultsFile, "add", add_then_die)
    with pytest.raises(_Interrupt):
        evaluate_parallel(
            agent, "sorting", ["canonical"], [0, 1], 2, results_path=path, num_workers=1, horizon=HORIZON
        )
    monkeypatch.setattr(ResultsFile, "add", original_add)
    assert len(ResultsFile(path).episodes) == 2
    summary = evaluate_parallel(
        agent, "sorting", ["canonical"], [0, 1], 2, results_path=path, num_workers=1, horizon=HORIZON
    )
    rf = ResultsFile(path)
    keys = [(r["run"], r["episode"]) for r in rf.episodes]
    assert sorted(keys) == [(0, 0), (0, 1), (1, 0), (1, 1)]  # every episode exactly once
    # the second call played only the two missing episodes: warm-up + horizon steps each (no success)
    assert summary["timing"]["canonical"]["env_steps"] == 2 * (WARMUP_STEPS + HORIZON)
    assert all(r["length"] == HORIZON and r["horizon"] == HORIZON for r in rf.episodes)
    # each record names the task's sub-goals; three random steps reach none of them
    from viola_envs import subgoal_names

    assert all(set(r["subgoals"]) == set(subgoal_names("sorting")) for r in rf.episodes)
    rates = summary["variants"]["canonical"]["subgoals"]
    assert rates == dict.fromkeys(subgoal_names("sorting"), 0.0) and list(rates) == list(
        subgoal_names("sorting")
    )
    assert summary["variants"]["canonical"]["episodes_per_run"] == {"0": 2, "1": 2}
    assert json.loads(path.with_suffix(".summary.json").read_text())["method"] == "VIOLA"
    # nothing left: a third call plays nothing
    again = evaluate_parallel(agent, "sorting", ["canonical"], [0, 1], 2, results_path=path, num_workers=1)
    assert again["timing"] == {} and len(ResultsFile(path).episodes) == 4


def test_restored_episodes_of_the_same_model_are_not_replayed_and_other_models_are_refused(tmp_path):
    """A machine that lost its results files (but kept their episodes, e.g. in a committed table JSON) puts
    them back and the evaluator resumes after them; episodes of another model never enter the file."""
    agent = make_agent(None, tmp_path)
    model = agent.save(tmp_path / "model.pt")
    lost = tmp_path / "lost.jsonl"
    evaluate_parallel(agent, "sorting", ["canonical"], [0], 2, results_path=lost, num_workers=1,
                      horizon=HORIZON, model_path=model)  # fmt: skip
    kept = ResultsFile(lost).episodes
    lost.unlink()

    path = tmp_path / "restored.jsonl"
    assert restore_results(path, agent, kept, task="sorting", model_path=model) == 2
    assert restore_results(path, agent, kept, task="sorting", model_path=model) == 0  # kept once
    assert ResultsFile(path).header["model_sha256"] == kept[0]["model_sha256"]
    summary = evaluate_parallel(agent, "sorting", ["canonical"], [0], 3, results_path=path, num_workers=1,
                                horizon=HORIZON, model_path=model)  # fmt: skip
    assert summary["timing"]["canonical"]["env_steps"] == WARMUP_STEPS + HORIZON  # scene 2 only
    assert sorted(r["episode"] for r in ResultsFile(path).episodes) == [0, 1, 2]

    other = make_agent(None, tmp_path / "other", region_position=False)
    other_model = other.save(tmp_path / "other.pt")
    fresh = tmp_path / "other.jsonl"
    with pytest.raises(ValueError, match="another model"):
        restore_results(fresh, other, kept, task="sorting", model_path=other_model)
    assert not fresh.exists()
    with pytest.raises(ValueError, match="task"):
        restore_results(fresh, agent, kept, task="stacking", model_path=model)


def test_episode_video_holds_every_frame_not_the_last_one_repeated(tmp_path):
    """The batched observation is overwritten in place each step; the video must keep copies."""
    import cv2

    agent = make_agent(None, tmp_path)
    evaluate_parallel(
        agent, "sorting", ["canonical"], [0], 1, results_path=tmp_path / "res.jsonl", num_workers=1,
        horizon=8, video_dir=tmp_path / "videos", video_episodes=[0],
    )  # fmt: skip
    cap = cv2.VideoCapture(str(tmp_path / "videos" / "sorting_canonical_run0_ep0.mp4"))
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1].astype(np.float32))
    assert len(frames) == 8
    # an untrained policy's sampled actions move the arm, so consecutive frames differ
    assert max(np.abs(a - b).mean() for a, b in zip(frames, frames[1:])) > 0.5


@pytest.mark.slow
def test_sigkill_and_resume_with_two_workers(tmp_path):
    """A real kill of `viola-rl eval` with 2 worker processes, then the same command again."""
    agent = make_agent(None, tmp_path)
    model = agent.save(tmp_path / "model.pt")
    res = tmp_path / "res.jsonl"
    cmd = [sys.executable, "-m", "viola_rl", "eval", str(model), "--task", "sorting", "--runs", "0",
           "--episodes", "6", "--workers", "2", "--horizon", "4", "--results", str(res), "--no-progress"]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.time() + 240
    while time.time() < deadline and (not res.exists() or len(res.read_text().splitlines()) < 3):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the evaluator and its env workers
    proc.wait()
    n_before = len(ResultsFile(res).episodes)
    assert 1 <= n_before < 6, "kill came too late or too early to test resuming"
    subprocess.run(
        cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300
    )
    episodes = [r["episode"] for r in ResultsFile(res).episodes]
    assert sorted(episodes) == list(range(6))
    assert np.all([r["length"] == 4 for r in ResultsFile(res).episodes])


def test_env_workers_propose_the_boxes_the_agent_would_and_the_policy_process_then_proposes_none(
    tmp_path, monkeypatch
):
    agent = make_agent(None, tmp_path)
    module, k = parallel.worker_proposals(agent)
    assert module is agent.get_proposal_module() and k == agent.policy_config.num_proposals
    scenes = parallel.stored_scenes("sorting", "canonical", [0], 1)
    env = parallel.worker_env_fn(
        "sorting", "canonical", agent.policy_config.image_size, 10, scenes, module, k
    )()
    try:
        td = env.reset()
        for _ in range(2):  # after the reset and after a step
            assert td["proposals"].shape == (k, 4) and "proposals" in env.observation_spec.keys()
            own = agent._proposals_for(td["agentview_image"][None])[0]
            assert torch.equal(td["proposals"], own)
            td = env.rand_step(td)["next"]
        from torchrl.envs.utils import check_env_specs

        check_env_specs(env)  # the declared proposal specs match what the transform writes
    finally:
        env.close()
    calls = []
    own_proposals = agent._proposals_for
    monkeypatch.setattr(agent, "_proposals_for", lambda img: calls.append(len(img)) or own_proposals(img))
    kw = dict(num_workers=1, horizon=HORIZON)
    evaluate_parallel(agent, "sorting", ["canonical"], [0], 1, results_path=tmp_path / "a.jsonl",
                      proposals_in_workers=True, **kw)  # fmt: skip
    assert calls == []
    evaluate_parallel(agent, "sorting", ["canonical"], [0], 1, results_path=tmp_path / "b.jsonl", **kw)
    assert len(calls) == HORIZON  # one batch per policy step, in this process
    assert parallel.worker_proposals(RandomPolicy(4)) is None


def _play_frames(policy, scenes: int, **run_kwargs) -> tuple[dict, dict, dict]:  # noqa: ANN001
    """``scenes`` stored scenes dealt to 2 worker processes, 4 policy steps each, every frame kept:
    (frames by episode, records by episode, timing)."""
    from viola_rl.evaluation.parallel import deal_scenes, run_episodes, stored_scenes, worker_env_fn

    queues = deal_scenes(stored_scenes("sorting", "canonical", [0], scenes), 2)
    fns = [worker_env_fn("sorting", "canonical", 32, 4 + WARMUP_STEPS, q) for q in queues]
    frames: dict = {}
    records: dict = {}
    timing = run_episodes(
        policy, fns, queues, horizon=4, on_episode=lambda s, r: records.__setitem__(s.episode, r),
        video_episodes=lambda s: True, on_video=lambda s, f: frames.__setitem__(s.episode, np.stack(f)),
        inference_threads=1, **run_kwargs,
    )  # fmt: skip
    return frames, records, timing


def _assert_same_episodes(a: dict, b: dict) -> None:
    """Each episode's frames in ``b`` are its own in ``a``. Software rendering is not bit-exact from run to run
    (about 2% of the values of a frame differ by a few levels), so the bar is what a routing mistake would look
    like: another worker's episode."""

    def diff(x: np.ndarray, y: np.ndarray) -> float:
        return float(np.abs(x.astype(np.float32) - y.astype(np.float32)).mean())

    assert sorted(a) == sorted(b)
    for ep in a:
        same = diff(a[ep], b[ep])
        other = min(diff(a[ep], b[o]) for o in b if o != ep)
        assert same < 0.25 * other, (ep, same, other)


def test_blocking_and_spin_waiting_parallel_envs_play_the_same_frames():
    """ParallelEnv with pipes (the default on a machine with no core to spare for TorchRL's busy-polling
    parent) and with shared-memory buffers: the same scenes and actions give the same frames, per worker."""
    blocking, _, _ = _play_frames(RandomPolicy(4, seed=0), 2, spin_wait=False)
    spinning, _, _ = _play_frames(RandomPolicy(4, seed=0), 2, spin_wait=True)
    assert sorted(blocking) == [0, 1] and blocking[0].shape[0] == 4
    _assert_same_episodes(blocking, spinning)


class _ConstantPolicy:
    """The same small motion every step: the frames then depend on the scene only."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):  # noqa: ANN001
        n = observation.batch_size[0]
        return np.tile(np.array([0.3, -0.2, 0.1, -1.0], dtype=np.float32), (n, 1)), state


def test_pipelined_and_lock_step_workers_play_the_same_episodes():
    """``run_episodes(pipeline=True)``: two batched envs (one worker process each here), each stepping while
    the policy acts for the other. Every scene is played once, to the horizon, and each episode's frames are its
    own scene's (a routing mistake would show the other worker's)."""
    from viola_rl.evaluation.parallel import run_episodes

    runs = {piped: _play_frames(_ConstantPolicy(), 3, pipeline=piped) for piped in (False, True)}
    for piped, (_, records, timing) in runs.items():
        assert sorted(records) == [0, 1, 2] and all(r["length"] == 4 for r in records.values())
        assert timing["env_steps"] == 3 * (4 + WARMUP_STEPS)
        assert timing["pipelined"] is piped and timing["inference_threads"] == 1  # what it ran with
    _assert_same_episodes(runs[False][0], runs[True][0])
    with pytest.raises(ValueError, match="at least 2 env workers"):
        run_episodes(
            _ConstantPolicy(), [lambda: None], [[]], horizon=4, on_episode=lambda s, r: None, pipeline=True
        )


def test_pipelined_evaluation_resumes_and_falls_back_to_lock_step_for_one_scene(tmp_path):
    """``evaluate_parallel(pipeline=True)`` records every scene once, and a resumed call with a single scene
    left (one queue: nothing to overlap) plays it in lock step instead of refusing."""
    agent = make_agent(None, tmp_path)
    path = tmp_path / "res.jsonl"
    kw = dict(results_path=path, num_workers=2, horizon=HORIZON, pipeline=True)
    first = evaluate_parallel(agent, "sorting", ["canonical"], [0], 3, **kw)
    assert sorted(r["episode"] for r in ResultsFile(path).episodes) == [0, 1, 2]
    assert first["timing"]["canonical"]["env_steps"] == 3 * (WARMUP_STEPS + HORIZON)
    evaluate_parallel(agent, "sorting", ["canonical"], [0], 4, **kw)  # scene 3 only
    assert sorted(r["episode"] for r in ResultsFile(path).episodes) == [0, 1, 2, 3]
