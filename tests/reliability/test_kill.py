"""kill -9 at seeded points of real `viola-rl` subprocesses, then the same command again (tests/reliability).

Each job runs with tiny settings. After its kills and resumes, its outputs equal an uninterrupted run's (bit for
bit for the deterministic jobs), no file under a final name is ever partial or different from the reference at
any kill point, and one more run of the command is a no-op (exit 0, no file changed). Every case starts
several processes of 3-10 s each (an uninterrupted reference, the killed runs, the resumes), so all are ``slow``:
2 seeded points per job, and 20. (The default suite's kill test of collection is
``tests/data/test_collect.py::test_collect_kill_and_resume``.)
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.data.test_collect import FAKE
from tests.reliability.kill_harness import (
    Job,
    assert_same,
    check_readable,
    hdf5_contents,
    python,
    run_kill_points,
    torch_file,
)
from viola_rl.data.synthetic import write_synthetic

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
SLOW_POINTS = 20


def _viola(args: str) -> list[str]:
    return [python(), "-m", "viola_rl", *args.split()]


# ---------------------------------------------------------------------------- collect
def _collect_setup(folder: Path) -> None:
    (folder / "fake_collect_env.py").write_text(FAKE)


def _collect_check(folder: Path, reference: dict) -> None:
    check_readable(folder)
    if (folder / "demos.hdf5").exists():  # only ever the complete dataset
        assert_same(hdf5_contents(folder / "demos.hdf5"), reference["demos"], "collect at a kill point")


COLLECT = Job(
    name="collect",
    setup=_collect_setup,
    command=lambda folder: _viola(
        "collect --task sorting --demos 6 --dataset demos.hdf5 --image-size 16 --workers 2 "
        "--env-factory fake_collect_env:make_env --expert fake_collect_env:make_expert"
    ),
    outputs=lambda folder: {"demos": hdf5_contents(folder / "demos.hdf5")},
    check_partial=_collect_check,
    env={"FAKE_DELAY": "0.01"},
)


# ---------------------------------------------------------------------------- propose
def _propose_setup(folder: Path) -> None:
    write_synthetic(folder / "demos.hdf5", [6, 5, 7, 4], image_size=32, seed=3)


def _propose_check(folder: Path, reference: dict) -> None:
    check_readable(folder)
    got = hdf5_contents(folder / "demos.hdf5")
    if any(k.endswith("/proposals") for k in got):  # the complete result, or the untouched input
        assert_same(got, reference["demos"], "propose at a kill point")
    else:
        original = folder.parent / "original"
        if not original.exists():
            original.mkdir()
            _propose_setup(original)
        assert_same(got, hdf5_contents(original / "demos.hdf5"), "propose at a kill point (input)")


PROPOSE = Job(
    name="propose",
    setup=_propose_setup,
    command=lambda folder: _viola(
        "propose --dataset demos.hdf5 --k 4 --batch-size 4 --threads 1 --no-progress"
    ),
    outputs=lambda folder: {"demos": hdf5_contents(folder / "demos.hdf5")},
    check_partial=_propose_check,
)


# ---------------------------------------------------------------------------- train
def _train_setup(folder: Path) -> None:
    write_synthetic(folder / "syn.hdf5", [8, 9], image_size=32, num_proposals=4, action_dim=4, seed=0)


def _train_outputs(folder: Path) -> dict:
    ckpt = folder / "runs/run/checkpoints"
    last = torch_file(ckpt / "last.pt")
    # numpy's and Python's global RNGs are never seeded nor drawn from by training: their saved states come
    # from the OS at each process start (two uninterrupted runs differ there too). torch's and the sampler's
    # generators are compared.
    last["rng"] = {k: v for k, v in last["rng"].items() if not k.startswith(("numpy", "python"))}
    return {
        "last": last,
        "best": torch_file(ckpt / "best.pt"),
        "model": torch_file(folder / "model.pt"),
    }


def _train_check(folder: Path, reference: dict) -> None:
    check_readable(folder)
    if (folder / "model.pt").exists():
        assert_same(torch_file(folder / "model.pt"), reference["model"], "train at a kill point")


TRAIN = Job(
    name="train",
    setup=_train_setup,
    command=lambda folder: _viola(
        "train --dataset syn.hdf5 --preset quick --total-steps 8 --set checkpoint_every=2 --set "
        "history=2 --log-dir runs --exp-name run --resume --logger none --no-progress --out "
        "model.pt"
    ),
    outputs=_train_outputs,
    check_partial=_train_check,
)


# ---------------------------------------------------------------------------- RPN pretraining
def _pretrain_setup(folder: Path) -> None:
    """Pre-rendered scenes (the job keeps existing chunks): coloured boxes on noise, so no simulator runs."""
    rng = np.random.default_rng(0)
    n, size = 8, 32
    images = rng.integers(0, 60, (n, size, size, 3), dtype=np.uint8)
    boxes = np.zeros((n, 40, 4), np.float32)
    counts = np.zeros(n, np.int64)
    for i in range(n):
        counts[i] = rng.integers(1, 4)
        for j in range(counts[i]):
            x0, y0 = rng.integers(0, size - 10, 2)
            w, h = rng.integers(6, 10, 2)
            images[i, y0 : y0 + h, x0 : x0 + w] = rng.integers(100, 256, 3)
            boxes[i, j] = (x0, y0, x0 + w, y0 + h)
    (folder / "out/scenes").mkdir(parents=True)
    np.savez_compressed(folder / "out/scenes/chunk_0000.npz", images=images, boxes=boxes, counts=counts)


def _pretrain_outputs(folder: Path) -> dict:
    ckpt = torch_file(folder / "out/ckpt.pt")
    return {"weights": torch_file(folder / "weights/rpn.pt"), "ckpt": {k: ckpt[k] for k in ("model", "step")}}


def _pretrain_check(folder: Path, reference: dict) -> None:
    check_readable(folder)
    if (folder / "weights/rpn.pt").exists():
        assert_same(torch_file(folder / "weights/rpn.pt"), reference["weights"], "pretrain at a kill point")


PRETRAIN = Job(
    name="rpn pretrain",
    setup=_pretrain_setup,
    command=lambda folder: _viola(
        "rpn pretrain --out out --weights weights/rpn.pt --frames 8 --small-frames 0 --image-size "
        "32 --steps 12 --batch 2 --ckpt-every 2 --precision fp32 --threads 1"
    ),
    outputs=_pretrain_outputs,
    check_partial=_pretrain_check,
)

# ---------------------------------------------------------------------------- eval and finetune (real env)
_CACHE: dict[str, Path] = {}


def _model_file(kind: str) -> Path:
    """A tiny untrained model file, built once per session in this process and copied into each folder."""
    if kind not in _CACHE:
        import tempfile

        folder = Path(tempfile.mkdtemp(prefix=f"kill_{kind}_"))
        if kind == "eval":
            from tests.evaluation._helpers import make_agent

            agent = make_agent(None, folder)
        else:
            from tests.online.tiny import tiny_bc

            agent = tiny_bc()
        _CACHE[kind] = agent.save(folder / "model.pt")
    return _CACHE[kind]


def _eval_setup(folder: Path) -> None:
    shutil.copy(_model_file("eval"), folder / "model.pt")


def _episodes(folder: Path) -> list[tuple]:
    from viola_rl.evaluation.results import ResultsFile

    eps = ResultsFile(folder / "res.jsonl").episodes
    return [(r["variant"], int(r["run"]), int(r["episode"]), int(r["length"])) for r in eps]


def _eval_check(folder: Path, reference: dict) -> None:
    check_readable(folder)
    if (folder / "res.jsonl").exists():
        got = _episodes(folder)
        assert len(got) == len(set(got)) and set(got) <= set(reference["episodes"]), got


EVAL = Job(
    name="eval",
    setup=_eval_setup,
    command=lambda folder: _viola(
        "eval model.pt --task sorting --runs 0 --episodes 4 --workers 1 --horizon 3 --results res.jsonl "
        "--no-progress --inference-threads 1"
    ),
    # episodes are played with sampled actions in env workers: the same episode set and counts, each once
    outputs=lambda folder: {"episodes": sorted(_episodes(folder))},
    check_partial=_eval_check,
    timeout_s=600,
)


def _finetune_setup(folder: Path) -> None:
    shutil.copy(_model_file("finetune"), folder / "model.pt")
    write_synthetic(folder / "demos.hdf5", [12, 9], image_size=32, action_dim=4)


def _seeded_rng(rng: dict | None) -> dict | None:
    """An RNG record without numpy's and Python's global states: fine-tuning never seeds nor draws from them,
    so they come from the OS at each process start (two uninterrupted runs differ there too)."""
    return None if rng is None else {k: v for k, v in rng.items() if not k.startswith(("numpy", "python"))}


def _finetune_outputs(folder: Path) -> dict:
    from viola_rl.agents.online import OnlineFinetuner
    from viola_rl.agents.online.checkpoint import buffers_folder

    state = torch_file(folder / "ft/online.pt")
    print(f"finetune episodes finished in {folder.name}: {state['counters']['episodes']}")
    state["rng"] = _seeded_rng(state["rng"])
    # the episodes in flight at the end (a longer run would go on with them); the in-process collector's RNG
    # record is the learner's (worker processes seed all of theirs)
    collection = state["collection"]
    if collection is not None and "rng" in collection:
        collection["rng"] = _seeded_rng(collection["rng"])
    buffers = buffers_folder(folder / "ft", state)
    ft = OnlineFinetuner.load(folder / "ft")
    contents = {
        name: rb[: len(rb)].to_dict() if len(rb) else None
        for name, rb in zip(("demos", "online", "success"), ft.data.buffers())
    }
    # bit-equal weights, optimisers, curve and buffers as well as the counters (one or two collector workers)
    return {"state": state, "buffers": (buffers.name, contents)}


def _finetune_check(folder: Path, reference: dict) -> None:
    from viola_rl.agents.online.checkpoint import MARKER, buffers_folder

    check_readable(folder)
    if (folder / "ft/online.pt").exists():  # a checkpoint is always whole: buffers of the same moment
        state = torch_file(folder / "ft/online.pt")
        buffers = buffers_folder(folder / "ft", state)
        assert (buffers / MARKER).is_file(), sorted(p.name for p in (folder / "ft").iterdir())
        assert state["counters"]["frames"] <= reference["state"]["counters"]["frames"]


FINETUNE = Job(
    name="finetune",
    setup=_finetune_setup,
    command=lambda folder: _viola(
        "finetune model.pt --dataset demos.hdf5 --frames 24 --checkpoint-every 8 --out ft --workers 1 "
        "--frames-per-batch 8 --batch-size 16 --horizon 10 --utd 0.5"
    ),
    outputs=_finetune_outputs,
    check_partial=_finetune_check,
    timeout_s=600,
)

# the default collector: two worker processes (MultiSyncCollector), whose episodes in flight a checkpoint holds too
FINETUNE_WORKERS = dataclasses.replace(
    FINETUNE,
    name="finetune_workers",
    command=lambda folder: _viola(
        "finetune model.pt --dataset demos.hdf5 --frames 24 --checkpoint-every 8 --out ft --workers 2 "
        "--frames-per-batch 8 --batch-size 16 --horizon 10 --utd 0.5"
    ),
)

# the same two envs on Ray actors (TorchRL's RayCollector) of the cluster `ray_cluster` starts (RAY_ADDRESS):
# a cluster of its own, as users run one, so a kill -9 of the driver takes only the job's actors with it
FINETUNE_RAY = dataclasses.replace(
    FINETUNE,
    name="finetune_ray",
    command=lambda folder: _viola(
        "finetune model.pt --dataset demos.hdf5 --frames 24 --checkpoint-every 8 --out ft --workers 2 "
        "--collector ray --frames-per-batch 8 --batch-size 16 --horizon 10 --utd 0.5"
    ),
    timeout_s=900,
)

QUICK_JOBS = {"collect": COLLECT, "propose": PROPOSE}
SLOW_JOBS = {"train": TRAIN, "rpn_pretrain": PRETRAIN, "eval": EVAL, "finetune": FINETUNE,
             "finetune_workers": FINETUNE_WORKERS}  # fmt: skip


def _run(job: Job, tmp_path: Path, n: int, seed: int) -> None:
    report = run_kill_points(job, tmp_path, n, seed=seed)
    assert report.kills >= max(1, n - 2), (
        f"{job.name}: only {report.kills} of {n} points killed a run: {report}"
    )
    print(f"{job.name}: {report}")


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(QUICK_JOBS))
def test_kill_two_points_then_resume_equals_uninterrupted(name: str, tmp_path: Path) -> None:
    """kill -9 of a quick job at 2 seeded points, resumed: outputs bit-equal to an uninterrupted run, rerun no-op."""
    _run(QUICK_JOBS[name], tmp_path, 2, seed=1)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SLOW_JOBS))
def test_kill_two_points_slow_jobs(name: str, tmp_path: Path) -> None:
    """kill -9 of a slow job at 2 seeded points, resumed: outputs as uninterrupted (see the job), rerun no-op."""
    _run(SLOW_JOBS[name], tmp_path, 2, seed=1)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted({**QUICK_JOBS, **SLOW_JOBS}))
def test_kill_twenty_points(name: str, tmp_path: Path) -> None:
    """kill -9 at 20 seeded points over the job's life, resumed after each: outputs as uninterrupted, rerun no-op."""
    _run({**QUICK_JOBS, **SLOW_JOBS}[name], tmp_path, SLOW_POINTS, seed=0)


@pytest.fixture(scope="module")
def ray_cluster():
    """A Ray cluster of 2 CPUs started with ``ray start`` (stopped after the module); the jobs join it through
    ``RAY_ADDRESS``."""
    pytest.importorskip("ray")
    import socket
    import subprocess

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    ray_cli = [python(), "-m", "ray.scripts.scripts"]
    start = [
        "start",
        "--head",
        f"--port={port}",
        "--num-cpus=2",
        "--include-dashboard=false",
        "--disable-usage-stats",
    ]
    subprocess.run(
        [*ray_cli, *start], check=True, capture_output=True, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
            yield os.environ["RAY_ADDRESS"]
    finally:
        subprocess.run([*ray_cli, "stop", "--force"], capture_output=True)


@pytest.mark.slow
@pytest.mark.parametrize("points", [2, SLOW_POINTS])
def test_kill_ray_finetune_then_resume_equals_uninterrupted(ray_cluster, points: int, tmp_path: Path) -> None:
    """kill -9 of fine-tuning on Ray actors at seeded points, resumed: outputs as uninterrupted, rerun no-op."""
    _run(FINETUNE_RAY, tmp_path, points, seed=1 if points == 2 else 0)
