"""Kill -9 a job at seeded points of its life, resume it, and compare with an uninterrupted run.

A :class:`Job` is a command line (the same one starts and resumes it, as a user would type it again), a folder
it writes, a function that reads its final outputs into comparable values and one that checks, after a kill,
that nothing there would be read as complete when it is not. :func:`run_kill_points`:

1. runs the job uninterrupted in a fresh folder (the reference), watching the folder's file tree: each change
   seen (a file appearing, growing, renamed, removed) is a *progress event*;
2. for each seeded kill point, ``(events k, delay d)``: starts the job, waits for ``k`` progress events and
   ``d`` more seconds, then SIGKILLs its whole process group (workers included), and checks the folder
   (:attr:`Job.check_partial`). A run that finishes before its kill point ends the chain: its outputs are
   compared with the reference and the point is tried again in a fresh folder, without the delay (where it
   kills, unless the machine is so loaded that the run saw fewer changes than the reference: then once more, at
   that run's last change but one);
3. resumes the last chain to the end and compares its outputs with the reference (:func:`assert_same`: equal
   arrays and tensors, bit for bit, or whatever the job's ``outputs`` reduces them to);
4. runs the command once more and checks that it exits 0 and leaves every file's bytes as they were, with no
   file added or removed (a no-op).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[2]
POLL_S = 0.005


@dataclasses.dataclass
class Job:
    """One resumable job: ``command(folder)`` is run in a fresh ``folder`` that ``setup(folder)`` prepared."""

    name: str
    command: Callable[[Path], list[str]]
    outputs: Callable[[Path], dict[str, Any]]
    setup: Callable[[Path], None] = lambda folder: None
    check_partial: Callable[[Path, dict[str, Any]], None] = lambda folder, reference: None
    env: dict[str, str] = dataclasses.field(default_factory=dict)
    timeout_s: float = 300.0
    #: what to compare exactly (default: everything ``outputs`` returns)
    description: str = ""


@dataclasses.dataclass
class Report:
    kills: int = 0  # runs killed at their point
    finished_early: int = 0  # runs that ended before their point
    chains: int = 0  # fresh folders used
    reference_s: float = 0.0
    reference_events: int = 0
    noop_s: float = 0.0
    points: list[tuple[int, float, str]] = dataclasses.field(default_factory=list)


def _env(job: Job) -> dict[str, str]:
    # "." first: a job's helper modules (a fake env) live in its folder, the working directory of its processes
    pythonpath = os.pathsep.join(p for p in (".", str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": pythonpath, **job.env}


def tree_state(folder: Path) -> tuple:
    """What a progress event changes: every file's relative path, size and mtime."""
    out = []
    for root, _, files in os.walk(folder):
        for name in files:
            p = Path(root) / name
            try:
                st = p.stat()
            except FileNotFoundError:
                continue
            out.append((str(p.relative_to(folder)), st.st_size, st.st_mtime_ns))
    return tuple(sorted(out))


def tree_digest(folder: Path, ignore: Callable[[str], bool] = lambda rel: False) -> dict[str, str]:
    """sha256 of every file's bytes, by relative path."""
    out = {}
    for root, _, files in os.walk(folder):
        for name in files:
            p = Path(root) / name
            rel = str(p.relative_to(folder))
            if not ignore(rel):
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def run(job: Job, folder: Path, kill_after: tuple[int, float] | None = None) -> tuple[str, int, float, str]:
    """Run the job in ``folder``; with ``kill_after=(k, d)`` SIGKILL it after ``k`` progress events + ``d`` s.

    Returns ``(outcome, progress events seen, seconds, stderr tail)``, outcome ``"killed"`` or ``"finished"``
    (a failed run raises with its stderr)."""
    t0 = time.perf_counter()
    log = folder.parent / f"{folder.name}.stderr"
    with open(log, "wb") as err:
        proc = subprocess.Popen(
            job.command(folder), env=_env(job), cwd=folder, stdout=subprocess.DEVNULL, stderr=err,
            start_new_session=True,
        )  # fmt: skip
        events, state = 0, tree_state(folder)
        kill_at = None if kill_after is None or kill_after[0] > 0 else time.perf_counter() + kill_after[1]
        try:
            while proc.poll() is None:
                if time.perf_counter() - t0 > job.timeout_s:
                    raise TimeoutError(f"{job.name}: no end after {job.timeout_s} s")
                if kill_at is not None and time.perf_counter() >= kill_at:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                    return "killed", events, time.perf_counter() - t0, ""
                time.sleep(POLL_S)
                now = tree_state(folder)
                if now != state:
                    events, state = events + 1, now
                    if kill_after is not None and kill_at is None and events >= kill_after[0]:
                        kill_at = time.perf_counter() + kill_after[1]
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    tail = log.read_text(errors="replace")[-3000:]
    if proc.returncode != 0:
        raise AssertionError(f"{job.name} exited {proc.returncode}:\n{tail}")
    if state != tree_state(folder):
        events += 1
    return "finished", events, time.perf_counter() - t0, tail


def fresh(job: Job, base: Path, name: str) -> Path:
    folder = base / name
    folder.mkdir(parents=True)
    job.setup(folder)
    return folder


def kill_points(seed: int, n: int, events: int, gap_s: float) -> list[tuple[int, float]]:
    """``n`` seeded points: ``k`` uniform over ``0..events-2`` (0: during start-up; after the last change but
    one, a job is finishing and exits before a kill lands) and a delay up to ``gap_s``."""
    rng = random.Random(seed)
    return [(rng.randint(0, max(events - 2, 0)), rng.uniform(0.0, gap_s)) for _ in range(n)]


def run_kill_points(job: Job, base: Path, n_points: int, seed: int = 0) -> Report:
    """Steps 1-4 of the module docstring; raises on any difference. Returns what happened."""
    report = Report()
    ref_dir = fresh(job, base, "reference")
    _, report.reference_events, report.reference_s, _ = run(job, ref_dir)
    reference = job.outputs(ref_dir)
    gap = report.reference_s / max(report.reference_events, 1)
    points = kill_points(seed, n_points, report.reference_events, min(gap, 1.0))
    folder = fresh(job, base, f"chain{report.chains}")
    for k, d in points:
        # a chain that ends before the point: check it, retry in a fresh folder (without the delay); a fresh
        # run that ends before it too saw fewer changes than the reference (a loaded machine merges some):
        # the last try kills at that run's last change but one
        seen = k
        for attempt in range(3):
            at = (k, d) if attempt == 0 else (k if attempt == 1 else min(k, max(seen - 2, 0)), 0.0)
            outcome, seen, dt, _ = run(job, folder, at)
            if outcome == "killed":
                report.kills += 1
                job.check_partial(folder, reference)
                break
            report.finished_early += 1
            assert_same(job.outputs(folder), reference, f"{job.name} after resumes ({folder.name})")
            report.chains += 1
            folder = fresh(job, base, f"chain{report.chains}")
        report.points.append((at[0], round(d, 3), outcome))
    outcome, *_ = run(job, folder)
    assert outcome == "finished"
    assert_same(job.outputs(folder), reference, f"{job.name} after {report.kills} kills and resumes")
    before = tree_digest(folder)
    _, _, report.noop_s, _ = run(job, folder)
    after = tree_digest(folder)
    changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    assert not changed, f"{job.name}: a resume of a finished job changed {changed}"
    return report


# ---------------------------------------------------------------------------- comparisons
def assert_same(got: Any, want: Any, where: str = "") -> None:
    """Recursive equality: numpy arrays and torch tensors bit for bit (dtype and shape too), floats exactly
    (NaN equal to NaN), dicts by keys."""
    import torch

    if isinstance(want, dict):
        assert isinstance(got, dict), f"{where}: {type(got)} is not a dict"
        assert sorted(map(str, got)) == sorted(map(str, want)), (
            f"{where}: keys differ: {sorted(set(map(str, got)) ^ set(map(str, want)))}"
        )
        for k in want:
            assert_same(got[k], want[k], f"{where}/{k}")
    elif isinstance(want, (list, tuple)):
        assert len(got) == len(want), f"{where}: length {len(got)} != {len(want)}"
        for i, (a, b) in enumerate(zip(got, want)):
            assert_same(a, b, f"{where}[{i}]")
    elif isinstance(want, torch.Tensor):
        assert isinstance(got, torch.Tensor) and got.dtype == want.dtype and got.shape == want.shape, where
        assert torch.equal(got.cpu(), want.cpu()) or (
            got.is_floating_point() and torch.equal(got.isnan(), want.isnan())
            and torch.equal(got.nan_to_num(), want.nan_to_num())
        ), f"{where}: tensors differ"  # fmt: skip
    elif isinstance(want, np.ndarray):
        assert isinstance(got, np.ndarray) and got.dtype == want.dtype and got.shape == want.shape, where
        assert np.array_equal(got, want, equal_nan=want.dtype.kind == "f"), f"{where}: arrays differ"
    elif isinstance(want, float) and np.isnan(want):
        assert isinstance(got, float) and np.isnan(got), f"{where}: {got} != nan"
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


def hdf5_contents(path: Path) -> dict[str, Any]:
    """Every dataset's array and every attribute of an HDF5 file, by name (raises on an unreadable file)."""
    out: dict[str, Any] = {}
    with h5py.File(path, "r") as f:

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()]
            for key, value in obj.attrs.items():
                out[f"{name}@{key}"] = (
                    value.item() if hasattr(value, "item") and np.ndim(value) == 0 else value
                )

        visit("/", f)
        f.visititems(visit)
    return {k: (np.asarray(v) if isinstance(v, (list, tuple)) else v) for k, v in out.items()}


def torch_file(path: Path) -> Any:
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


def is_temporary(rel: str) -> bool:
    """Names writers use for unfinished files (never read as outputs)."""
    name = Path(rel).name
    return ".tmp" in name or name.endswith(".tmp") or ".parts" in rel or name.startswith(".buffers.")


def check_readable(folder: Path) -> list[str]:
    """Open every finished-looking file under ``folder`` (not a temporary name) as its suffix says: ``.pt``
    with ``weights_only=True``, ``.hdf5`` every dataset, ``.json`` parsed, ``.npz`` every array, ``.jsonl``
    every complete line. Raises on a file that does not read; returns the files checked."""
    checked = []
    for root, _, files in os.walk(folder):
        for name in files:
            p = Path(root) / name
            rel = str(p.relative_to(folder))
            if is_temporary(rel):
                continue
            if p.suffix == ".pt":
                torch_file(p)
            elif p.suffix == ".hdf5":
                hdf5_contents(p)
            elif p.suffix == ".json":
                json.loads(p.read_text())
            elif p.suffix == ".npz":
                with np.load(p) as d:
                    [d[k] for k in d.files]
            elif p.suffix == ".jsonl":
                for line in p.read_bytes().splitlines(keepends=True):
                    if line.endswith(b"\n"):
                        json.loads(line)
            else:
                continue
            checked.append(rel)
    return checked


def python() -> str:
    return sys.executable
