"""Builders of the bad inputs of ``test_malformed_inputs.py`` (each makes one malformed file in a test's
``tmp_path`` from the small synthetic dataset, or the shipped scenes, the other tests use) and the entry points
a user would hand them to."""

from __future__ import annotations

import io
import json
import random
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

import viola_envs.initial_states as ist
from viola_rl.agents.imitation import ImitationAgent
from viola_rl.data.hdf5 import DatasetError
from viola_rl.data.sampler import SequenceDataset
from viola_rl.data.synthetic import write_synthetic
from viola_rl.data.validation import validate
from viola_rl.proposals.dataset import propose_dataset
from viola_rl.proposals.rpn import SimRPN

Edit = Callable[[h5py.File], Any]


@dataclass(frozen=True)
class Case:
    """One malformed input, the entry point that must refuse it, and what the refusal must say."""

    id: str
    says: str
    """The input and the expected outcome, in one line (listed in ``results/reliability.md``)."""
    make: Callable[[Path], tuple[Callable[[], Any], Path | None]]
    """Builds the bad input in tmp_path; returns the call that must refuse it and the file it must name."""
    error: type[BaseException]
    names: tuple[str, ...]
    """What the message must name (key, value)."""
    fix: str
    """Words of the message that say what to do."""


def case(id_: str, says: str, make, error: type[BaseException], names, fix: str) -> Case:
    return Case(id_, says, make, error, tuple(names), fix)


def on(build: Callable[[Path], Any], call: Callable[[Any], Any], named: bool = True):
    """A case's ``make``: build the input with ``build(tmp)``, then ``call(it)``; ``named``: the message must
    name the file (False where the bad input is a value, not the file)."""

    def make(tmp: Path):
        path = build(tmp)
        return (lambda: call(path)), (path if named else None)

    return make


def nothing(tmp: Path) -> None:
    """``build`` of a case whose bad input is a value, not a file."""
    return None


# ------------------------------------------------------------------------------------------ HDF5
def demos(tmp: Path, k: int = 4) -> Path:
    """Two demos (6 and 5 steps) of 32 px frames with K proposals, as the other tests make them."""
    return write_synthetic(tmp / "demos.hdf5", [6, 5], image_size=32, num_proposals=k)


def edited(*edits: Edit, k: int = 4) -> Callable[[Path], Path]:
    """``build``: the synthetic demos with ``edits`` applied (h5py, in order)."""

    def build(tmp: Path) -> Path:
        path = demos(tmp, k)
        with h5py.File(path, "r+") as f:
            for edit in edits:
                edit(f)
        return path

    return build


def put(key: str, value: Callable[[np.ndarray], np.ndarray]) -> Edit:
    """Replace dataset ``key`` with ``value(its array)``."""

    def edit(f: h5py.File) -> None:
        new = value(f[key][()])
        del f[key]
        f[key] = new

    return edit


def assign(key: str, index: Any, value: Any) -> Edit:
    """``f[key][index] = value``."""

    def edit(f: h5py.File) -> None:
        f[key][index] = value

    return edit


def delete(key: str, attr: str | None = None) -> Edit:
    """Delete group/dataset ``key``, or its attribute ``attr``."""

    def edit(f: h5py.File) -> None:
        if attr is None:
            del f[key]
        else:
            del f[key].attrs[attr]

    return edit


def truncated(tmp: Path) -> Path:
    """The synthetic demos cut to a third of their size (an interrupted copy)."""
    good = demos(tmp)
    bad = tmp / "truncated.hdf5"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 3])
    return bad


def file_with(name: str, data: bytes) -> Callable[[Path], Path]:
    """``build``: a file ``name`` holding ``data``."""

    def build(tmp: Path) -> Path:
        (tmp / name).write_bytes(data)
        return tmp / name

    return build


# ------------------------------------------------------------------------------------------ entry points
KEYS = ["agentview_image", "robot0_eye_in_hand_image", "robot0_joint_pos", "robot0_gripper_qpos"]
OBS_KEYS = [f"obs/{k}" for k in KEYS]
REDO = "re-collect the dataset"  # what the readers say about a demo they cannot use
IMAGE0, IMAGE1 = "data/demo_0/obs/agentview_image", "data/demo_1/obs/agentview_image"


def cut_checkpoint(tmp: Path) -> Path:
    """``build``: the synthetic demos and a training checkpoint ``last.pt`` cut to its first 64 bytes."""
    demos(tmp)
    return file_with("last.pt", random.Random(1).randbytes(64))(tmp)


def agent(path: Path | None, **kw: Any) -> ImitationAgent:
    """ImitationAgent(dataset=path) with the quick preset (K = 4), as a user builds one to train."""
    return ImitationAgent(None, path, "quick", logger=None, **kw)


def windows(path: Path, keys: list[str] = KEYS) -> SequenceDataset:
    """The training dataset VIOLA.learn samples from (windows of T = 3 steps)."""
    return SequenceDataset(path, keys, seq_len=3, batch_size=2)


def validate_problem(word: str) -> Callable[[Path], None]:
    """validate() raises listing every problem: re-raise the header (it names the file) and the problem
    line holding ``word``."""

    def call(path: Path) -> None:
        with pytest.raises(DatasetError) as err:
            validate(path)
        header, *problems = str(err.value).splitlines()
        lines = [line.strip() for line in problems if word in line]
        assert lines, str(err.value)
        raise DatasetError(f"{header} {lines[0]}")

    return call


def propose(k: int = 4) -> Callable[[Path], Any]:
    """propose_dataset with an untrained tiny RPN (every case fails before it proposes)."""
    return lambda path: propose_dataset(path, SimRPN(width=8, channels=16), "test", k=k, progress=False)


# ------------------------------------------------------------------------------------------ checkpoints
class RunsCode:
    """Pickles as a call to ``Path.touch(marker)``: what a malicious checkpoint would run when unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def torch_file(name: str, payload: Callable[[], Any]) -> Callable[[Path], Path]:
    """``build``: ``torch.save(payload(), tmp/name)`` (``name`` may be ``folder/file``); returns the file, or
    its folder when ``name`` has one (what OnlineFinetuner.load takes)."""
    import torch

    def build(tmp: Path) -> Path:
        path = tmp / name
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(payload(), path)
        return path.parent if "/" in name else path

    return build


# ------------------------------------------------------------------------------------------ initial states
def scenes_dir(tmp: Path, name: str, data: bytes, manifest: dict | None = None) -> Path:
    """A scenes folder holding file ``name`` (and a manifest)."""
    folder = tmp / "scenes"
    folder.mkdir(exist_ok=True)
    (folder / name).write_bytes(data)
    if manifest is not None:
        (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def stacking_as_sorting(with_manifest: bool) -> Callable[[Path], Path]:
    """``build``: Stacking's shipped canonical scenes (Sorting's state size too) under Sorting's file name,
    with Stacking's manifest entry under that name or without a manifest."""

    def build(tmp: Path) -> Path:
        data = (ist.DATA_DIR / "stacking_canonical.npz").read_bytes()
        manifest = None
        if with_manifest:
            entry = json.loads((ist.DATA_DIR / "manifest.json").read_text())["files"][
                "stacking_canonical.npz"
            ]
            manifest = {
                "format": 1,
                "n_runs": 3,
                "n_episodes": 100,
                "files": {"sorting_canonical.npz": entry},
            }
        return scenes_dir(tmp, "sorting_canonical.npz", data, manifest)

    return build


def npz_bytes(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def scenes_file(data: bytes) -> Callable[[Path], Path]:
    """``build``: a scenes folder whose ``sorting_canonical.npz`` holds ``data`` (no manifest)."""
    return lambda tmp: scenes_dir(tmp, "sorting_canonical.npz", data)


def load_sorting_scenes(folder: Path):
    return ist.load("sorting", "canonical", directory=folder, check_model=False)
