"""Two processes writing one output: the second is refused with one line naming the first, never an interleaved
file (tests/reliability). Outputs are guarded by :class:`viola_rl.atomic.OutputLock` (``fcntl.flock`` on
``<output>.lock``): the results JSONL of ``viola-rl eval``, the HDF5 of ``viola-rl collect`` / ``propose``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tests.data.test_collect import FAKE
from viola_rl.atomic import OutputLock, OutputLockedError
from viola_rl.data.writer import DemoWriter
from viola_rl.evaluation.results import ResultsFile

REPO = Path(__file__).resolve().parents[2]
HEADER = {"task": "sorting", "model_sha256": "abc"}
RESULTS_PY = str(REPO / "viola_rl/evaluation/results.py")

# a second process that writes a results file the way an evaluation does: header, then episodes, slowly. It
# loads results.py by path: the viola_rl.evaluation package imports torch and the env stack (seconds), and the
# file's writer needs only numpy and viola_rl.atomic (the real `viola-rl eval` case is the slow test below).
APPENDER = textwrap.dedent(
    """
    import importlib.util, sys, time
    spec = importlib.util.spec_from_file_location("results", sys.argv[4])
    results = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(results)
    rf = results.ResultsFile(sys.argv[1])
    rf.start({"task": "sorting", "model_sha256": "abc"})
    print("started", flush=True)
    for i in range(int(sys.argv[2])):
        rf.add({"variant": "canonical", "run": 0, "episode": i, "success": True, "length": 5, "by": "first"})
        time.sleep(float(sys.argv[3]))
    """
)


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=f".{os.pathsep}{REPO}", OMP_NUM_THREADS="1")


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen(
        args,
        cwd=cwd,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


@contextlib.contextmanager
def _paused(proc: subprocess.Popen):
    """``proc``'s process group stopped (SIGSTOP) while the block runs: it keeps its lock, and cannot finish
    before the second writer tries, however slowly that one starts on a loaded machine."""
    os.killpg(proc.pid, signal.SIGSTOP)
    try:
        yield
    finally:
        os.killpg(proc.pid, signal.SIGCONT)


def _wait_for(cond, timeout: float = 60.0, proc: subprocess.Popen | None = None) -> None:
    deadline = time.time() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process ended early: {proc.stderr.read()[-2000:]}")
        assert time.time() < deadline, "timed out"
        time.sleep(0.02)


def _lines(path: Path) -> list[dict]:
    data = path.read_bytes()
    assert data.endswith(b"\n")
    return [json.loads(line) for line in data.splitlines()]


def test_second_results_writer_is_refused_while_the_first_appends(tmp_path: Path) -> None:
    """Two processes appending to one results JSONL: the second is refused naming the first; no line interleaves."""
    path = tmp_path / "res.jsonl"
    first = _start([sys.executable, "-c", APPENDER, str(path), "6", "0.1", RESULTS_PY], tmp_path)
    assert first.stdout.readline().strip() == "started"
    with pytest.raises(OutputLockedError) as e:
        ResultsFile(path).start(HEADER)
    message = str(e.value)
    assert "\n" not in message and f"pid {first.pid}" in message and "another evaluation" in message
    reader = ResultsFile(path)  # reading while it writes is fine, and cuts nothing
    assert reader.header["model_sha256"] == "abc"
    assert first.wait(30) == 0
    lines = _lines(path)
    assert [r["type"] for r in lines] == ["header"] + ["episode"] * 6
    assert [r["episode"] for r in lines[1:]] == list(range(6)) and {r["by"] for r in lines[1:]} == {"first"}
    rf = ResultsFile(path)  # the first one is done: the file is free again
    rf.start(HEADER)
    rf.add({"variant": "canonical", "run": 0, "episode": 6, "success": False, "length": 5})
    assert len(ResultsFile(path).episodes) == 7
    del rf  # the lock goes with its holder; the lock file too
    assert not Path(f"{path}.lock").exists()


def test_a_killed_writer_never_blocks_the_next(tmp_path: Path) -> None:
    """kill -9 of a results writer mid-run: its stale lock file does not block the resume; torn line cut."""
    path = tmp_path / "res.jsonl"
    first = _start([sys.executable, "-c", APPENDER, str(path), "1000", "0.01", RESULTS_PY], tmp_path)
    assert first.stdout.readline().strip() == "started"
    _wait_for(lambda: len(path.read_bytes().splitlines()) > 3, proc=first)
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    assert Path(f"{path}.lock").exists()  # left by the killed process, unlocked by its death
    rf = ResultsFile(path)
    rf.start(HEADER)
    n = len(rf.episodes)
    assert n >= 3 and sorted(r["episode"] for r in rf.episodes) == list(range(n))


def test_second_dataset_writer_is_refused(tmp_path: Path) -> None:
    """Two writers of one HDF5 dataset (collector, propose): the second is refused naming the first's pid."""
    path = tmp_path / "demos.hdf5"
    holder = _start(
        [sys.executable, "-c", "import sys, time; from viola_rl.atomic import OutputLock; "
         "lock = OutputLock(sys.argv[1], 'a collector').acquire(); print('locked', flush=True); time.sleep(60)",
         str(path)],
        tmp_path,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(OutputLockedError, match=f"pid {holder.pid}") as e:
            DemoWriter(path)
        assert "\n" not in str(e.value) and "wait for it to finish, or write to another path" in str(e.value)
        from viola_rl.proposals.dataset import propose_dataset

        with pytest.raises(OutputLockedError, match=f"pid {holder.pid}"):
            propose_dataset(path, None, "src", k=4, progress=False)  # refused before the model is used
    finally:
        os.killpg(holder.pid, signal.SIGKILL)
        holder.wait()
    with OutputLock(path):  # free once the holder is gone
        pass


def test_lock_is_reentrant_within_a_process(tmp_path: Path) -> None:
    """One process may hold an output's lock from several objects (an evaluation resumed in-process)."""
    path = tmp_path / "res.jsonl"
    a = ResultsFile(path)
    a.start(HEADER)
    b = ResultsFile(path)
    b.start(HEADER)
    b.add({"variant": "canonical", "run": 0, "episode": 0, "success": True, "length": 5})
    del a, b
    assert not Path(f"{path}.lock").exists()


@pytest.mark.slow
def test_two_collectors_into_one_dataset(tmp_path: Path) -> None:
    """Two real `viola-rl collect` into one HDF5: the second exits 1 in one line; the first's dataset is intact."""
    (tmp_path / "fake_collect_env.py").write_text(FAKE)
    cmd = [sys.executable, "-m", "viola_rl", "collect", "--task", "sorting", "--demos", "4", "--dataset", "demos.hdf5",
           "--image-size", "16", "--workers", "1", "--env-factory", "fake_collect_env:make_env",
           "--expert", "fake_collect_env:make_expert"]  # fmt: skip
    first = _start(cmd, tmp_path)
    lock = tmp_path / "demos.hdf5.lock"
    _wait_for(lambda: lock.exists() and lock.read_text().startswith("pid"), proc=first)
    with _paused(first):
        second = subprocess.run(cmd, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120)
    assert second.returncode == 1, second.stderr[-2000:]
    errors = [line for line in second.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and f"pid {first.pid}" in errors[0] and "Traceback" not in second.stderr
    assert first.wait(120) == 0, first.stderr.read()[-2000:]
    from viola_rl.data.validation import validate

    validate(tmp_path / "demos.hdf5")


@pytest.mark.slow
def test_two_evaluations_into_one_results_file(tmp_path: Path) -> None:
    """Two real `viola-rl eval` into one results JSONL: the second is refused; the file holds each episode once."""
    from tests.evaluation._helpers import make_agent

    model = make_agent(None, tmp_path).save(tmp_path / "model.pt")
    res = tmp_path / "res.jsonl"
    cmd = [sys.executable, "-m", "viola_rl", "eval", str(model), "--task", "sorting", "--runs", "0", "--episodes",
           "3", "--workers", "1", "--horizon", "3", "--results", str(res), "--no-progress"]  # fmt: skip
    first = _start(cmd, tmp_path)
    _wait_for(lambda: res.exists() and res.read_bytes().endswith(b"\n"), timeout=240, proc=first)
    with _paused(first):
        second = subprocess.run(cmd, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=240)
    assert second.returncode == 1, second.stderr[-2000:]
    errors = [line for line in second.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and "another evaluation" in errors[0] and f"pid {first.pid}" in errors[0], errors
    assert first.wait(600) == 0, first.stderr.read()[-2000:]
    lines = _lines(res)
    assert [r["type"] for r in lines] == ["header", "episode", "episode", "episode"]
    assert sorted(r["episode"] for r in lines[1:]) == [0, 1, 2]
