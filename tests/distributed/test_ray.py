"""Evaluation, demo collection and online roll-outs on Ray (a local 2-CPU cluster): the same records as the local
evaluator and collector for the same seeds, an actor killed mid-episode loses nothing and counts nothing twice,
and online fine-tuning's actors collect and resume as the local worker processes do.

The Ray tests are ``slow`` (``pytest -m slow tests/distributed``): on the project's 2-core machine, beside a
training job, the first four took 170 s (a local cluster starts in about 7 s, each actor imports the stack and
builds its env in 5-30 s); the two online ones take minutes more. They skip where Ray is not installed; the
test of the missing-Ray message needs no Ray and runs by default."""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tests.data.test_collect import FAKE, FAKE_ARGS
from tests.evaluation._helpers import make_agent
from viola_rl.data.hdf5 import load_demos
from viola_rl.evaluation.parallel import evaluate_parallel
from viola_rl.evaluation.results import ResultsFile

REPO = Path(__file__).resolve().parents[2]
HORIZON, SCENES = 6, 4


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    """A local Ray cluster of 2 CPUs whose workers import this repository and the fake collection env."""
    ray = pytest.importorskip("ray")
    fake_dir = tmp_path_factory.mktemp("fake_env")
    (fake_dir / "fake_collect_env.py").write_text(FAKE)
    sys.path.insert(0, str(fake_dir))
    path = os.pathsep.join([str(REPO), str(fake_dir), os.environ.get("PYTHONPATH", "")])
    env_vars = {"PYTHONPATH": path, "FAKE_DELAY": "0.02", "OMP_NUM_THREADS": "1"}
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": env_vars})
    yield ray
    ray.shutdown()
    sys.path.remove(str(fake_dir))


@pytest.fixture(scope="module")
def local_eval(tmp_path_factory):
    """The local evaluator's records and videos (one env worker) of SCENES scenes, sampled actions."""
    tmp = tmp_path_factory.mktemp("local")
    agent = make_agent(None, tmp)
    evaluate_parallel(agent, "sorting", ["canonical"], [0], SCENES, results_path=tmp / "r.jsonl",
                      num_workers=1, horizon=HORIZON, video_dir=tmp / "v", video_episodes=range(SCENES))  # fmt: skip
    return agent, _records(tmp / "r.jsonl"), tmp / "v"


def _records(path: Path) -> dict[tuple[int, int], dict]:
    return {(r["run"], r["episode"]): r for r in ResultsFile(path).episodes}


def _frames(path: Path) -> np.ndarray:
    import cv2

    cap, out = cv2.VideoCapture(str(path)), []
    while (got := cap.read())[0]:
        out.append(got[1].astype(np.float32))
    return np.stack(out)


def _video(folder: Path, e: int) -> np.ndarray:
    return _frames(folder / f"sorting_canonical_run0_ep{e}.mp4")


@pytest.mark.slow
def test_ray_plays_each_scene_as_the_local_evaluator(ray_cluster, local_eval, tmp_path):
    agent, local, local_videos = local_eval
    path = tmp_path / "ray.jsonl"
    out = evaluate_parallel(agent, "sorting", ["canonical"], [0], SCENES, results_path=path, num_workers=2,
                            horizon=HORIZON, ray=True, video_dir=tmp_path / "v", video_episodes=range(SCENES))  # fmt: skip
    assert _records(path) == local and len(ResultsFile(path).episodes) == SCENES
    assert out["timing"]["canonical"]["episodes"] == SCENES and out["timing"]["canonical"]["replaced"] == 0
    for e in range(SCENES):  # the same actions give the same frames
        assert np.array_equal(_video(tmp_path / "v", e), _video(local_videos, e)), e
    # the check can fail: another seed draws other actions, so the arm moves elsewhere
    other = tmp_path / "other"
    evaluate_parallel(agent, "sorting", ["canonical"], [0], 1, results_path=tmp_path / "o.jsonl", num_workers=2,
                      horizon=HORIZON, ray=True, seed=1, video_dir=other, video_episodes=[0])  # fmt: skip
    assert np.abs(_video(other, 0) - _video(local_videos, 0)).mean() > 0.5


class _StallOnce:
    """The agent, except that the first actor to reach its third policy step writes its pid to ``marker``
    and hangs there (mid-episode) until it is killed."""

    def __init__(self, agent, marker: Path) -> None:
        self.agent, self.marker, self.calls = agent, str(marker), 0

    def __getattr__(self, name: str):
        if name.startswith("__") or name in ("agent", "marker", "calls"):
            raise AttributeError(name)
        return getattr(self.agent, name)

    def predict(self, observation, state=None, episode_start=None, deterministic=False):  # noqa: ANN001
        self.calls += 1
        if self.calls == 3:
            try:
                fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pass
            else:
                os.write(fd, str(os.getpid()).encode())
                os.close(fd)
                time.sleep(600)
        return self.agent.predict(observation, state, episode_start, deterministic)


@pytest.mark.slow
def test_a_killed_actor_loses_no_scene_and_counts_none_twice(ray_cluster, local_eval, tmp_path, monkeypatch):
    from viola_rl.evaluation import ray_eval

    agent, local, _ = local_eval
    marker, pools = tmp_path / "stalled.pid", []
    init = ray_eval.ScenePool.__init__

    def keep(self, *args, **kwargs) -> None:
        init(self, *args, **kwargs)
        pools.append(self)

    monkeypatch.setattr(ray_eval.ScenePool, "__init__", keep)

    def kill_the_stalled_actor() -> None:
        deadline = time.time() + 120
        while not (marker.exists() and marker.read_text()) and time.time() < deadline:
            time.sleep(0.05)
        ray_cluster.kill(pools[0].pids[int(marker.read_text())], no_restart=True)

    killer = threading.Thread(target=kill_the_stalled_actor, daemon=True)
    killer.start()
    path = tmp_path / "ray.jsonl"
    out = evaluate_parallel(_StallOnce(agent, marker), "sorting", ["canonical"], [0], SCENES, results_path=path,
                            num_workers=2, horizon=HORIZON, ray=True)  # fmt: skip
    killer.join(5)
    assert out["timing"]["canonical"]["replaced"] == 1  # the actor died mid-episode and was replaced
    keys = [(r["run"], r["episode"]) for r in ResultsFile(path).episodes]
    assert sorted(keys) == sorted(local)  # every scene once
    assert _records(path) == local  # and the re-dealt scene replayed as it plays locally


@pytest.mark.slow
def test_ray_collection_keeps_the_local_demos_even_when_an_actor_dies(ray_cluster, tmp_path, monkeypatch):
    from viola_rl.data import collect

    local = tmp_path / "local.hdf5"
    collect.collect_demos("sorting", 5, local, image_size=16, workers=1, **FAKE_ARGS)
    make_pool, pools, stored = collect._make_pool, [], []
    store = collect._store

    def keep(*args, **kwargs):
        pools.append(make_pool(*args, **kwargs))
        return pools[-1]

    def store_then_kill(parts, result):  # after the first result, kill the actor still busy with another
        out = store(parts, result)
        stored.append(out["k"])
        if len(stored) == 1:
            (actor, _, _), *_ = pools[0].running.values()
            ray_cluster.kill(actor, no_restart=True)
        return out

    monkeypatch.setattr(collect, "_make_pool", keep)
    monkeypatch.setattr(collect, "_store", store_then_kill)
    path = tmp_path / "ray.hdf5"
    stats = collect.collect_demos("sorting", 5, path, image_size=16, workers=2, ray=True, **FAKE_ARGS)
    assert pools[0].stats["replaced"] == 1
    assert len(stored) == len(set(stored)) == stats.attempts  # each attempt stored once
    keys = ["robot0_gripper_qpos", "agentview_image"]
    a, b = load_demos(local, keys), load_demos(path, keys)
    assert a.shape == b.shape
    for key in ("action", "robot0_gripper_qpos", "agentview_image"):
        assert np.array_equal(a[key].numpy(), b[key].numpy()), key


def test_ray_flag_without_ray_says_how_to_install(monkeypatch, tmp_path):
    from viola_rl.commands import eval as eval_cmd
    from viola_rl.data import collect

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as if it were not installed
    for main, argv in (
        (eval_cmd.main, [str(tmp_path / "model.pt"), "--task", "sorting", "--ray"]),
        (collect.main, ["--task", "sorting", "--dataset", str(tmp_path / "d.hdf5"), "--ray", "auto"]),
    ):
        with pytest.raises(SystemExit) as e:
            main(argv)
        message = str(e.value)
        assert "needs Ray" in message and 'pip install -e ".[distributed]"' in message
        assert "\n" not in message


@pytest.mark.slow
def test_online_ray_collector_syncs_the_policy_weights_each_round(ray_cluster, tmp_path):
    """collector="ray": TorchRL's RayCollector, remote collectors acting with the weights of the last update."""
    import torch

    from tests.online.tiny import ONLINE, tiny_bc
    from viola_rl.agents.online import OnlineFinetuner
    from viola_rl.data.synthetic import write_synthetic

    demos = write_synthetic(tmp_path / "demos.hdf5", [12, 9], image_size=32, action_dim=4)
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, **{**ONLINE, "collector": "ray", "num_workers": 2})
    policy = ft.make_policy(explore=True)
    collector = ft._make_collector(policy, 16)
    name = "encoder.net.action_token"

    def remote_weight(i: int) -> torch.Tensor:
        return ray_cluster.get(collector.remote_collectors[i].cascade_execute.remote("policy.state_dict"))[
            name
        ]

    try:
        batch = next(iter(collector))
        assert batch.shape == (2, 4)  # one slice of frames_per_batch=8 from each remote collector
        with torch.no_grad():
            dict(policy.named_parameters())[name].add_(1.0)  # what an update does to the local policy
        local = dict(policy.named_parameters())[name].detach().clone()
        assert not torch.allclose(remote_weight(0), local)  # the remote copies still act with the old weights
        collector.update_policy_weights_()
        next(iter(collector))  # the update lands before the remote collectors' next batch
        for i in range(2):
            assert torch.allclose(remote_weight(i), local), i
    finally:
        collector.shutdown()
    updates = []
    ft.learn(16, progress_bar=False, callback=lambda agent, m: updates.append(agent.updates))
    assert ft.frames == 16 and updates == [
        4,
        8,
    ]  # 2 batches of 8 frames from the 2 actors, UTD 0.5 after each


@pytest.mark.slow
def test_online_ray_actors_collect_and_resume_as_worker_processes_do(ray_cluster, monkeypatch, tmp_path):
    """collector="ray" collects what two local worker processes collect (actors seeded like the workers, each
    with its own trajectory ids, so two actors' episodes are never joined into one), and its episodes in flight
    at a checkpoint go on after a resume: the resumed run equals the uninterrupted worker-process run."""
    from tests.online.stand_in import stand_in_env
    from tests.online.test_resume import TWO, _state
    from tests.online.tiny import tiny_bc
    from tests.reliability.kill_harness import assert_same
    from viola_rl.agents.online import OnlineFinetuner, common
    from viola_rl.data.synthetic import write_synthetic

    monkeypatch.setattr(common, "make_collector_env", stand_in_env)  # actors unpickle it from tests/online
    demos = write_synthetic(tmp_path / "demos.hdf5", [12, 9], image_size=32, action_dim=4)
    reference = OnlineFinetuner(tiny_bc(), dataset=demos, **TWO).learn(32, progress_bar=False)
    assert reference.episodes >= 2
    ray_run = {**TWO, "collector": "ray"}
    first = OnlineFinetuner(tiny_bc(), dataset=demos, **ray_run)
    first.learn(24, progress_bar=False, checkpoint_dir=tmp_path / "ck", checkpoint_every=8)
    workers = first._in_flight["workers"]
    in_flight = sum(len(w["steps"]["action"]) for w in workers if w["steps"] is not None)
    assert len(workers) == 2 and in_flight == 24 - len(first.replay.online_buffer)  # both actors' episodes
    resumed = OnlineFinetuner.load(tmp_path / "ck").learn(32, progress_bar=False)
    assert_same(_state(resumed), _state(reference))
    assert_same(resumed._in_flight, reference._in_flight)
