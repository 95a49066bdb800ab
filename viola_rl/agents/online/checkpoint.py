"""The layout of ``online.pt`` (what :meth:`OnlineFinetuner.save` writes beside ``bc.pt`` and ``buffers/``), and
the reading of older layouts.

Format 3 (``"viola_rl.online/3"``)::

    format, method, config, task, dataset
    networks        the method's own modules: IBRL {"loss": IBRLLoss}, AWR {"awr_loss": AWRLoss}, filtered BC {}
    bc_head         the GMM head (shared with the BC agent; the fine-tuned one)
    encoder         the encoder (fine-tuned with finetune_encoder=True; read by viola_rl.modules.compose too)
    optimizers      {name: Adam state}, the method's own
    counters, curve, rng
    legacy_weights  None, or the inert tensors of a format-1 checkpoint (see :func:`upgrade`)
    collection      None, or the episode in flight where collection stopped (``resume.py``: its env's reset,
                    its collected steps, the current observation, the policy's token history, the RNGs);
                    with worker processes ``{"workers": [one such record per worker]}``; with Ray (and as
                    older versions wrote it for worker processes) ``{"dropped_steps": n}``

Crash safety of :func:`save`: the buffers are written completely into a fresh hidden folder with a marker
(``counters.json``: the frames, updates and episodes they belong to), then ``online.pt`` is replaced
atomically (the commit point), and only then are older buffer folders removed and the new one renamed to
``buffers``. :func:`load_buffers` reads the folder whose marker matches ``online.pt``'s counters, so a kill at
any point leaves an ``online.pt`` and the buffers of the same moment. The next save tidies the folder up; where
none follows (the finished run started again), :func:`finish_save` does what the killed save had left to do.

Format 2 (``"viola_rl.online/2"``) had no ``collection`` (a resume started fresh episodes: the steps of the
episodes in flight were lost); it reads as ``collection=None``. Format 1 (``"viola_rl.online/1"``) had ``loss``
(IBRL's actor, twin critics and their targets) for EVERY method, and ``awr_loss`` (None unless AWR), in place
of ``networks`` and ``legacy_weights``. Everything is a tensor, number, string, list or dict, so
``torch.load(weights_only=True)`` reads all three.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from viola_rl.agents.online import resume
from viola_rl.agents.rng import get_rng_state, set_rng_state
from viola_rl.atomic import atomic_torch_save, atomic_write_json, remove_stale_temporaries
from viola_rl.modules.saved import CheckpointError, load_weights_only, refuse_newer_format

if TYPE_CHECKING:
    from viola_rl.agents.online.base import OnlineFinetuner

__all__ = [
    "FORMAT",
    "FORMAT_V1",
    "FORMAT_V2",
    "finish_save",
    "finetuner_state",
    "load_buffers",
    "read",
    "restore",
    "save",
    "upgrade",
]

FORMAT = "viola_rl.online/3"
FORMAT_V2 = "viola_rl.online/2"
FORMAT_V1 = "viola_rl.online/1"
#: the replay buffers saved under ``buffers/``: demos, all online episodes, successful online episodes
BUFFER_NAMES = ("demos", "online", "success")
#: the marker in a buffer folder: the counters of the state it belongs to
MARKER = "counters.json"


def upgrade(state: dict[str, Any], where: str = "the checkpoint") -> dict[str, Any]:
    """``state`` in format 3 (a format-3 state is returned as it is; a format-2 or 1 one is converted)."""
    fmt = state.get("format") if isinstance(state, dict) else None
    if fmt == FORMAT:
        return state
    if fmt == FORMAT_V2:
        return {**state, "format": FORMAT, "collection": None}
    known = f"{FORMAT!r}, {FORMAT_V2!r} and {FORMAT_V1!r}"
    refuse_newer_format(fmt, where, FORMAT, FORMAT_V2, FORMAT_V1)
    if fmt != FORMAT_V1:
        raise CheckpointError(
            f"{where} is not an OnlineFinetuner checkpoint (format {fmt!r}, expected {known}); pass the "
            "folder OnlineFinetuner.save() wrote"
        )
    method = state["config"]["method"]
    new = {k: v for k, v in state.items() if k not in ("loss", "awr_loss")}
    new.update(format=FORMAT, method=method, legacy_weights=None, collection=None)
    if method == "ibrl":
        new["networks"] = {"loss": state["loss"]}
        return new
    new["networks"] = {"awr_loss": state["awr_loss"]} if method == "awr" else {}
    # Format 1 built IBRL's actor, twin critics and target copies for awr and filtered_bc too, and saved them
    # in "loss". Neither method reads them (both act with the GMM head; AWR learns a state-value critic of its
    # own), so the new code builds no such networks and loads these weights into nothing, on purpose. They are
    # kept as inert tensors for one reason: OnlineFinetuner.weights() hashed them, and that hash is the
    # model_sha256 that keys results files, so dropping them would orphan the results of every old checkpoint.
    new["legacy_weights"] = {f"online.{k}": v for k, v in state["loss"].items()}
    return new


def finetuner_state(ft: OnlineFinetuner) -> dict[str, Any]:
    """``ft``'s ``online.pt`` in format 3 (the layout above)."""
    return {
        "format": FORMAT,
        "method": ft.config.method,
        "config": ft.config.to_dict(),
        "task": ft.task,
        "dataset": None if ft.dataset is None else str(ft.dataset),
        "networks": ft._network_state(),
        "bc_head": ft.bc_head.state_dict(),
        "encoder": ft.encoder.state_dict(),
        "optimizers": {k: v.state_dict() for k, v in ft.optimizers.items()},
        "counters": {
            "frames": ft.frames,
            "updates": ft.updates,
            "episodes": ft.episodes,
            "update_debt": ft._update_debt,
            "demos_loaded": ft._demos_loaded,
            "pretrain": ft.pretrain_metrics,
            "demo_capacity": ft.data.demo_capacity,
        },
        "curve": {k: list(v) for k, v in ft.curve.items()},
        "rng": get_rng_state(),
        "legacy_weights": ft._legacy_weights,
        # inside learn() the live collector's episodes in flight, else the ones learn() stopped with (or loaded)
        "collection": resume.snapshot(*ft._live) if ft._live is not None else ft._in_flight,
    }


def restore(ft: OnlineFinetuner, state: dict[str, Any]) -> None:
    """Load ``state`` (format 3, or an older one) into ``ft``, a fine-tuner of the same method."""
    state = upgrade(state)
    if state["method"] != ft.config.method:
        raise ValueError(
            f"this state is of a method={state['method']!r} fine-tuner, not {ft.config.method!r}: load it with "
            f"OnlineFinetuner.load(path), or into OnlineFinetuner(..., method={state['method']!r})"
        )
    ft._load_network_state(state["networks"])
    ft._legacy_weights = state.get("legacy_weights")
    ft.bc_head.load_state_dict(state["bc_head"])
    ft.encoder.load_state_dict(state["encoder"])
    for k, opt in ft.optimizers.items():
        opt.load_state_dict(state["optimizers"][k])
    c = state["counters"]
    ft.frames, ft.updates, ft.episodes = int(c["frames"]), int(c["updates"]), int(c["episodes"])
    ft._update_debt, ft._demos_loaded = float(c["update_debt"]), bool(c["demos_loaded"])
    ft.pretrain_metrics = c.get("pretrain")
    ft.curve = {k: list(v) for k, v in state["curve"].items()}
    set_rng_state(state["rng"])
    ft._in_flight = state["collection"]


def _counters(state: dict[str, Any]) -> dict[str, int]:
    return {k: int(state["counters"][k]) for k in ("frames", "updates", "episodes")}


def save(ft: OnlineFinetuner, path: str | os.PathLike, include_buffer: bool = True) -> Path:
    """Write ``path/`` = ``bc.pt`` (the BC agent), ``online.pt``, ``config.json`` and ``buffers/`` (crash-safe:
    see the module docstring)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    for name in ("bc.pt", "online.pt", "config.json"):  # temporary files of a save that was killed
        remove_stale_temporaries(path / name)
    ft.bc.save(path / "bc.pt")
    state = ft.state_dict()
    new = None
    if include_buffer:
        new = Path(tempfile.mkdtemp(prefix=".buffers.", dir=path))
        for name, rb in zip(BUFFER_NAMES, ft.data.buffers()):
            if len(rb):
                rb.dumps(new / name)
        atomic_write_json(new / MARKER, _counters(state))
    atomic_torch_save(state, path / "online.pt")  # the commit point
    _after_commit(path, new, ft.config.to_dict())
    return path


def _after_commit(path: Path, folder: Path | None, config: dict[str, Any]) -> None:
    """What follows the commit point: the other buffer folders go, ``folder`` becomes ``buffers``, and
    ``config.json`` is written (unless it holds ``config`` already)."""
    if folder is not None:
        for old in _buffer_folders(path):
            if old != folder:
                shutil.rmtree(old)
        if folder != path / "buffers":
            os.replace(folder, path / "buffers")
    file = path / "config.json"
    if not file.is_file() or json.loads(file.read_text()) != json.loads(json.dumps(config)):
        atomic_write_json(file, config, indent=2)


def finish_save(path: str | os.PathLike) -> None:
    """Complete a save of ``path`` killed after its commit point (its buffers still under their temporary name,
    or no ``config.json``), as that save would have; a complete folder is left as it is. For a run that has
    nothing left to do (``viola-rl finetune`` again after the last frame), so saves no more."""
    path = Path(path)
    state = read(path)
    folder = buffers_folder(path, state)
    _after_commit(path, folder if folder.is_dir() else None, state["config"])


def _buffer_folders(path: Path) -> list[Path]:
    return sorted(p for p in [path / "buffers", *path.glob(".buffers.*")] if p.is_dir())


def buffers_folder(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """The buffer folder of ``path`` that goes with ``state`` (``online.pt``): the one whose marker holds its
    counters (a save killed after its commit point left it under its temporary name), else ``buffers``."""
    path = Path(path)
    want = _counters(state)
    for folder in _buffer_folders(path):
        marker = folder / MARKER
        if marker.is_file() and json.loads(marker.read_text()) == want:
            return folder
    return path / "buffers"


def read(path: str | os.PathLike) -> dict[str, Any]:
    """``path/online.pt`` in format 3 (read with ``weights_only=True``)."""
    path = Path(path)
    if path.is_file():
        raise NotADirectoryError(
            f"{path} is a file; OnlineFinetuner.load takes the folder OnlineFinetuner.save() wrote (a VIOLA "
            "model file loads with ImitationAgent.load)"
        )
    file = path / "online.pt"
    fix = "pass the folder OnlineFinetuner.save() wrote (it holds online.pt, bc.pt and buffers/)"
    return upgrade(load_weights_only(file, "OnlineFinetuner checkpoint", fix), str(file))


def load_buffers(ft: OnlineFinetuner, path: str | os.PathLike, demo_capacity: int) -> None:
    """Rebuild ``ft``'s buffers (the demo buffer sized ``demo_capacity``) and fill them from the buffer folder
    that goes with ``path/online.pt`` (:func:`buffers_folder`)."""
    ft.data.reset(demo_capacity)
    folder = buffers_folder(path, read(path))
    for name, rb in zip(BUFFER_NAMES, ft.data.buffers()):
        if (folder / name).exists():
            rb.loads(folder / name)
