"""A full disk and a read-only output folder: every writer fails with one clear line naming the file, and leaves
no half-written file under the final name (tests/reliability).

A full disk is a real small tmpfs where this process may mount one (root with CAP_SYS_ADMIN), and everywhere a
per-process file-size limit (``RLIMIT_FSIZE``, the ``ulimit -f`` of a shell: writes past it fail with EFBIG in
Python and in C libraries such as HDF5 alike). A read-only folder is ``chmod 555`` where that stops this
process (not root), else a read-only tmpfs mount; the variant that cannot be made here is skipped.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from viola_rl.atomic import OutputError, atomic_torch_save, atomic_write_json
from viola_rl.data.writer import DemoWriter
from viola_rl.evaluation.results import ResultsFile

FULL_BYTES = 64 * 1024  # the tmpfs size and the file-size limit
BIG = 512 * 1024  # a payload that does not fit


def _mount(target: Path, *options: str) -> bool:
    target.mkdir(parents=True, exist_ok=True)
    cmd = ["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(target)]
    try:
        return subprocess.run(cmd, capture_output=True, timeout=10).returncode == 0
    except (FileNotFoundError, subprocess.TimeoutExpired):
        return False


def _umount(target: Path) -> None:
    subprocess.run(["umount", "-l", str(target)], capture_output=True, timeout=10)


@contextlib.contextmanager
def _file_size_limit(limit: int) -> Iterator[None]:
    """Writes past ``limit`` bytes of any file fail with EFBIG (SIGXFSZ ignored, as a shell's ulimit -f)."""
    old = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, old[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old)
        signal.signal(signal.SIGXFSZ, handler)


class Full:
    """A folder on a full disk: ``with full.writing():`` around the write that must fail."""

    def __init__(self, folder: Path, kind: str) -> None:
        self.folder, self.kind = folder, kind

    def writing(self) -> contextlib.AbstractContextManager:
        return _file_size_limit(FULL_BYTES) if self.kind == "ulimit" else contextlib.nullcontext()


@pytest.fixture(params=["tmpfs", "ulimit"])
def full(request, tmp_path: Path) -> Iterator[Full]:
    folder = tmp_path / "out"
    if request.param == "tmpfs":
        if not _mount(folder, f"size={FULL_BYTES}"):
            pytest.skip(
                "cannot mount a tmpfs here (needs root with CAP_SYS_ADMIN); the ulimit case covers it"
            )
        try:
            yield Full(folder, "tmpfs")
        finally:
            _umount(folder)
    else:
        folder.mkdir()
        yield Full(folder, "ulimit")


@pytest.fixture(params=["chmod", "ro-mount"])
def readonly(request, tmp_path: Path) -> Iterator[Path]:
    folder = tmp_path / "ro"
    if request.param == "chmod":
        folder.mkdir()
        folder.chmod(0o555)
        probe = folder / f".probe{uuid.uuid4().hex}"
        try:
            probe.write_text("x")
        except PermissionError:
            yield folder
        else:
            probe.unlink()
            pytest.skip("chmod does not stop this process from writing (root); the ro-mount case covers it")
        finally:
            folder.chmod(0o755)
    else:
        if not _mount(folder, "ro", "size=1m"):
            pytest.skip("cannot mount a read-only tmpfs here (needs root with CAP_SYS_ADMIN)")
        try:
            yield folder
        finally:
            _umount(folder)


def _one_line(err: BaseException, path: Path) -> str:
    text = str(err)
    assert "\n" not in text and str(path) in text, text
    return text


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != "lost+found")


def _demo(t: int = 40, size: int = 64) -> dict:
    rng = np.random.default_rng(0)
    dones = np.zeros(t, np.int64)
    dones[-1] = 1
    return {
        "obs": {
            "agentview_image": rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8),
            "robot0_joint_pos": rng.normal(size=(t, 7)),
        },
        "actions": rng.uniform(-1, 1, (t, 4)).astype(np.float32),
        "rewards": dones.astype(np.float64),
        "dones": dones,
        "states": rng.normal(size=(t, 10)),
    }


# ---------------------------------------------------------------------------- disk full
def test_atomic_json_and_torch_writes_on_a_full_disk_keep_the_old_file(full: Full) -> None:
    """Disk full: atomic JSON and torch writes raise one line naming the file; the old file stays, no temporary."""
    old = atomic_write_json(full.folder / "card.json", {"v": 1})
    with full.writing(), pytest.raises(OutputError) as e:
        atomic_write_json(old, {"v": "x" * BIG})
    assert "disk is full" in _one_line(e.value, old) or "larger than" in str(e.value)
    assert json.loads(old.read_text()) == {"v": 1} and _names(full.folder) == ["card.json"]
    with full.writing(), pytest.raises(OutputError) as e:
        atomic_torch_save({"w": torch.zeros(BIG // 4)}, full.folder / "weights.pt")
    _one_line(e.value, full.folder / "weights.pt")
    assert _names(full.folder) == ["card.json"]


def test_training_checkpoint_on_a_full_disk(full: Full) -> None:
    """Disk full: a trainer's last.pt/best.pt write raises one line; no checkpoint file is left half-written."""
    from tensordict import TensorDict

    from viola_rl.agents.presets import TrainConfig
    from viola_rl.agents.trainer import Trainer

    net = torch.nn.Linear(3, BIG // 12)

    class Loss(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, td):
            return TensorDict({"loss_mse": (self.net(td["x"]) ** 2).mean()}, [])

    def sample():
        return TensorDict({"x": torch.randn(4, 3)}, [4])

    cfg = TrainConfig(total_steps=2, checkpoint_every=2, checkpoint_batches=1, batch_size=4, precision="fp32")
    ckpt = full.folder / "checkpoints"
    trainer = Trainer(net, Loss(), sample, cfg, steps_per_epoch=2, channels_last=False, checkpoint_dir=ckpt)
    with full.writing(), pytest.raises(OutputError) as e:
        trainer.fit(progress_bar=False)
    assert "checkpoints" in _one_line(e.value, ckpt)
    assert [p for p in ckpt.iterdir()] == []  # neither best.pt nor last.pt, and no temporary file


def test_hdf5_writer_on_a_full_disk(full: Full) -> None:
    """Disk full: the HDF5 dataset writer's shard and assembly raise one line; no file under the final name."""
    writer = DemoWriter(full.folder / "demos.hdf5")
    with full.writing(), pytest.raises(OutputError) as e:
        writer.add(_demo(t=60), key="demo_0")  # 60 frames of 64 px: 737 kB
    _one_line(e.value, writer.parts_dir / "demo_0.hdf5")
    assert writer.keys() == [] and list(writer.parts_dir.iterdir()) == []
    writer.add(_demo(t=2, size=8), key="demo_0")
    writer.add(_demo(t=2, size=8), key="demo_1")
    if full.kind == "tmpfs":  # fill the disk but one page
        st = os.statvfs(full.folder)
        with contextlib.suppress(OSError), open(full.folder / "ballast", "wb") as f:
            f.write(b"\0" * max(0, st.f_bavail * st.f_frsize - 4096))
        ctx = contextlib.nullcontext()
    else:  # a limit smaller than the assembled file
        ctx = _file_size_limit(4096)
    with ctx, pytest.raises(OutputError) as e:
        writer.finalize()
    _one_line(e.value, writer.path)
    assert not writer.path.exists()
    assert set(_names(full.folder)) - {"ballast"} == {"demos.hdf5.lock", "demos.hdf5.parts"}
    assert writer.keys() == ["demo_0", "demo_1"]  # the shards are kept for the next try


def test_results_jsonl_on_a_full_disk_keeps_only_complete_lines(full: Full) -> None:
    """Disk full: an evaluation's JSONL append raises one line; the file is cut back to its last complete line."""
    path = full.folder / "res.jsonl"
    rf = ResultsFile(path)
    rf.start({"task": "sorting", "model_sha256": "abc"})
    rf.add({"variant": "canonical", "run": 0, "episode": 0, "success": True, "length": 5})
    size = path.stat().st_size
    with full.writing(), pytest.raises(OutputError) as e:
        rf.add(
            {"variant": "canonical", "run": 0, "episode": 1, "success": True, "length": 5, "pad": "x" * BIG}
        )
    _one_line(e.value, path)
    assert path.stat().st_size == size and path.read_bytes().endswith(b"\n")
    assert ResultsFile(path).done() == {("canonical", 0, 0)}


# ---------------------------------------------------------------------------- read-only folder
def test_writers_in_a_read_only_folder(readonly: Path) -> None:
    """Read-only output folder: JSON, torch, HDF5 and JSONL writers each raise one line naming the file."""
    for write, target in (
        (lambda p: atomic_write_json(p, {"a": 1}), readonly / "x.json"),
        (lambda p: atomic_torch_save({"a": torch.ones(2)}, p), readonly / "x.pt"),
        (lambda p: DemoWriter(p).add(_demo(t=2, size=8)), readonly / "x.hdf5"),
        (lambda p: ResultsFile(p).start({"task": "sorting", "model_sha256": "abc"}), readonly / "x.jsonl"),
    ):
        with pytest.raises(OutputError) as e:
            write(target)
        assert "read-only" in str(e.value) or "permission" in str(e.value), str(e.value)
        assert "\n" not in str(e.value) and str(readonly) in str(e.value)
    assert _names(readonly) == []


def test_cli_reports_a_read_only_folder_in_one_line(readonly: Path, tmp_path: Path) -> None:
    """`viola-rl collect` into a read-only folder: exit 1 and one line naming the file, no traceback."""
    cmd = [sys.executable, "-m", "viola_rl", "collect", "--task", "sorting", "--demos", "1",
           "--dataset", str(readonly / "demos.hdf5")]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    lines = [line for line in out.stderr.splitlines() if "error" in line.lower()]
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert len(lines) == 1 and str(readonly) in lines[0] and "read-only" in lines[0] + lines[0].lower(), lines


def test_an_hdf5_write_error_is_recognised(tmp_path: Path) -> None:
    """HDF5 reports a failed write without errno; the library's text still makes it a one-line OutputError."""
    from viola_rl.atomic import as_output_error

    err = OSError("Unable to synchronously create file (unable to open file: name = 'x', errno = 30, error "
                  "message = 'Read-only file system', flags = 13, o_flags = 242)")  # fmt: skip
    out = as_output_error(err, tmp_path / "x.hdf5")
    assert isinstance(out, OutputError) and "read-only" in str(out) and out.errno == 30
    assert as_output_error(ValueError("bad"), tmp_path) is None
    with h5py.File(tmp_path / "ok.hdf5", "w"):
        pass
