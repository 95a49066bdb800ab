"""Demonstrations in robomimic's HDF5 layout: the format itself, written one demo at a time and read back.

Layout (as robomimic documents it)::

    data                      attrs: total (int, number of samples), env_args (JSON string)
    data/demo_<i>             attrs: num_samples (int), model_file (MJCF XML string), optional source
                              (who made it: "scripted:<expert>" or "human:<device>")
    data/demo_<i>/obs/<key>   images (T, H, W, 3) uint8; proprio (T, D) float64 (robosuite's dtype)
    data/demo_<i>/next_obs/<key>   optional, same shapes
    data/demo_<i>/actions     (T, A) float32
    data/demo_<i>/rewards     (T,) float64
    data/demo_<i>/dones       (T,) int64
    data/demo_<i>/states      (T, S) float64 (MuJoCo flattened state, for exact replay)
    mask/train, mask/valid    arrays of demo names (bytes, e.g. b"demo_0")

robomimic casts every array it loads to float32 (images are converted later), so float64 proprio and
float32 actions are both read correctly by it.

This module holds what every other one builds on: :class:`DatasetError`, opening a file, demo names and
splits, the checks every reader applies (:func:`obs_problem`: image and proposal layouts; :func:`read_env_args`),
:func:`write_shard` (one demo, checked and cast to the dtypes above, written atomically) and the
readers (:func:`iter_demos`, :func:`load_demos`, :func:`obs_stats`). Assembling shards into the main file
crash-safely is :mod:`viola_rl.data.writer`; checking a whole file is :mod:`viola_rl.data.validation`.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

if TYPE_CHECKING:  # torch is imported lazily: collector workers only write shards and skip its import
    import torch
    from tensordict import TensorDict

__all__ = [
    "DatasetError",
    "demo_names",
    "iter_demos",
    "load_demos",
    "obs_problem",
    "obs_stats",
    "open_dataset",
    "write_shard",
]

_DEMO_RE = re.compile(r"^demo_(\d+)$")
#: keys renamed on load (everything else keeps its HDF5 name)
_RENAME = {"actions": "action", "rewards": "reward", "dones": "done", "states": "state"}
#: what to do about a demo whose content is unusable (it cannot be repaired in place)
REDO_DEMO = "re-collect the dataset, or delete that demo (h5py: del f['data/<demo>']) and its name in mask/"
#: what to do about a missing or unreadable ``data.attrs["env_args"]``
ENV_ARGS_FIX = (
    "set it to the JSON of the env that made the demos (h5py: f['data'].attrs['env_args'] = "
    "json.dumps(env.env_args()) for a viola_envs task) or re-collect the dataset"
)


class DatasetError(ValueError):
    """A dataset file is missing, unreadable, or does not follow the expected layout."""


# --------------------------------------------------------------------------- opening / names
def open_dataset(path: str | os.PathLike, mode: str = "r") -> h5py.File:
    """Open an HDF5 file, turning h5py's low-level errors into a :class:`DatasetError` naming the file."""
    path = Path(path)
    if mode in ("r", "r+") and not path.exists():
        raise DatasetError(f"dataset file {path} does not exist (collect it with `viola-rl collect`)")
    try:
        return h5py.File(path, mode)
    except OSError as e:
        raise DatasetError(
            f"cannot open {path} as HDF5 ({e}); the file is truncated or corrupt, e.g. a copy or a "
            "collection was interrupted. Re-create it (collection resumes from its .parts/ shards)."
        ) from e


def read_env_args(f: h5py.File) -> dict[str, Any]:
    """``data.attrs["env_args"]`` (robomimic: a JSON object with ``env_name``, ``type``, ``env_kwargs``);
    :class:`DatasetError` when it is missing or not a JSON object."""
    if "data" not in f or "env_args" not in f["data"].attrs:
        raise DatasetError(f"{f.filename}: data has no attr env_args; {ENV_ARGS_FIX}")
    raw = f["data"].attrs["env_args"]
    try:
        env_args = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    except (TypeError, ValueError):
        env_args = None
    if not isinstance(env_args, dict):
        raise DatasetError(
            f"{f.filename}: data attr env_args is not a JSON object ({raw!r:.60}); {ENV_ARGS_FIX}"
        )
    return env_args


def _demo_sort_key(name: str) -> int:
    m = _DEMO_RE.match(name)
    return int(m.group(1)) if m else -1


def demo_names(f: h5py.File, split: str | Sequence[str] | None = None) -> list[str]:
    """Demo names in numeric order; ``split`` = ``"train"``/``"valid"`` (from ``mask/``) or a list."""
    if "data" not in f:
        raise DatasetError(
            f"{f.filename}: no 'data' group, so it is not a robomimic-layout dataset; pass a file written by "
            "`viola-rl collect` (or viola_rl.data.DemoWriter)"
        )
    names = sorted((k for k in f["data"].keys() if _DEMO_RE.match(k)), key=_demo_sort_key)
    if split is None:
        return names
    if isinstance(split, str):
        if "mask" not in f or split not in f["mask"]:
            have = list(f["mask"].keys()) if "mask" in f else []
            raise DatasetError(f"{f.filename}: no split mask/{split} (available: {have})")
        wanted = [n.decode() if isinstance(n, bytes) else str(n) for n in f["mask"][split][()]]
    else:
        wanted = list(split)
    missing = [n for n in wanted if n not in f["data"]]
    if missing:
        raise DatasetError(
            f"{f.filename}: split refers to demos not in data/: {missing[:5]}; rewrite mask/ with the demos "
            "that exist (DemoWriter.finalize does) or pass another split"
        )
    return sorted(wanted, key=_demo_sort_key)


# --------------------------------------------------------------------------- checks
def obs_problem(key: str, shape: Sequence[int], dtype: Any, *, image: bool | None = None) -> str | None:
    """What is wrong with an ``obs/<key>`` dataset of this shape and dtype (with what to do), or None.

    Images (``*_image`` keys, or any key with ``image=True``) must be ``(T, H, W, 3)`` uint8, as robomimic
    stores them; ``proposals`` must be ``(T, K, 4)`` boxes."""
    shape, dtype = tuple(int(n) for n in shape), np.dtype(dtype)
    if key.endswith("_image") if image is None else image:
        if len(shape) == 4 and shape[-1] != 3 and shape[1] == 3:
            return (
                f"obs/{key} is channels-first {shape}; robomimic images are channels-last (T, H, W, 3): "
                "rewrite it as arr.transpose(0, 2, 3, 1)"
            )
        if len(shape) != 4 or shape[-1] != 3:
            return f"obs/{key} has shape {shape}; images must be (T, H, W, 3) RGB: re-collect the dataset"
        if dtype != np.uint8:
            return (
                f"obs/{key} is {dtype}; images must be uint8 in 0..255 (robomimic's layout): convert them "
                "(e.g. (x >> 8).astype(np.uint8) for 16-bit frames) and rewrite the dataset"
            )
    if key == "proposals" and (len(shape) != 3 or shape[-1] != 4):
        return (
            f"obs/{key} has shape {shape}; proposals must be (T, K, 4) XYXY boxes: re-run "
            "`viola-rl propose --dataset PATH`"
        )
    return None


def _first_nonfinite(arr: np.ndarray) -> int | None:
    """The first step of ``arr`` (float, (T, ...)) holding a NaN or inf, or None."""
    if arr.dtype.kind != "f":
        return None
    bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(1)
    return int(np.argmax(bad)) if bad.any() else None


# --------------------------------------------------------------------------- writing
def _as_demo_arrays(demo: Mapping[str, Any]) -> dict[str, Any]:
    """Check a demo mapping and return it with numpy arrays in robomimic dtypes."""
    for k in ("obs", "actions"):
        if k not in demo:
            raise DatasetError(f"demo is missing required entry {k!r} (have {sorted(demo)})")
    actions = np.asarray(demo["actions"], dtype=np.float32)
    if actions.ndim != 2:
        raise DatasetError(f"actions must be (T, A), got shape {actions.shape}")
    t = actions.shape[0]
    if t == 0:
        raise DatasetError("demo has no steps")
    if not np.isfinite(actions).all():
        bad = int(np.argwhere(~np.isfinite(actions))[0, 0])
        raise DatasetError(f"demo has a non-finite action at step {bad}")
    out: dict[str, Any] = {"actions": actions}
    out["rewards"] = np.asarray(demo.get("rewards", np.zeros(t)), dtype=np.float64)
    dones = demo.get("dones")
    if dones is None:
        dones = np.zeros(t, dtype=np.int64)
        dones[-1] = 1
    out["dones"] = np.asarray(dones, dtype=np.int64)
    if "states" in demo:
        out["states"] = np.asarray(demo["states"], dtype=np.float64)
    for group in ("obs", "next_obs"):
        if group not in demo:
            continue
        out[group] = {}
        for key, val in demo[group].items():
            arr = np.asarray(val)
            # images uint8, proprio float64 as robosuite gives it, other floats float32, bool/int kept
            out[group][key] = (
                arr.astype(np.float32) if arr.dtype.kind == "f" and arr.dtype != np.float64 else arr
            )
    for name, arr in [(k, out[k]) for k in ("rewards", "dones", "states") if k in out] + [
        (f"{g}/{k}", v) for g in ("obs", "next_obs") for k, v in out.get(g, {}).items()
    ]:
        if arr.shape[0] != t:
            raise DatasetError(f"demo entry {name} has {arr.shape[0]} steps but actions has {t}")
    out["model_file"] = str(demo.get("model_file", ""))
    # extra demo attributes, e.g. ``source``: who made the demo ("scripted:<expert>", "human:keyboard")
    out["attrs"] = {str(k): v for k, v in (demo.get("attrs") or {}).items()}
    return out


def _write_demo_group(grp: h5py.Group, demo: Mapping[str, Any], compression: str | None) -> None:
    grp.attrs["num_samples"] = int(demo["actions"].shape[0])
    grp.attrs["model_file"] = demo["model_file"]
    for key, value in demo.get("attrs", {}).items():
        grp.attrs[key] = value
    for k in ("actions", "rewards", "dones", "states"):
        if k in demo:
            grp.create_dataset(k, data=demo[k])
    for group in ("obs", "next_obs"):
        for key, arr in demo.get(group, {}).items():
            comp = compression if arr.dtype == np.uint8 else None
            grp.create_dataset(f"{group}/{key}", data=arr, compression=comp)


def write_shard(
    parts_dir: str | os.PathLike,
    key: str,
    demo: Mapping[str, Any],
    *,
    env_args: Mapping[str, Any] | None = None,
    compression: str | None = None,
) -> Path:
    """Write one demo as ``<parts_dir>/<key>.hdf5`` via a temporary file and ``os.replace`` (atomic).

    Safe to call from several processes at once with distinct keys (used by the collector's workers).
    """
    arrays = _as_demo_arrays(demo)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", key):
        raise ValueError(f"shard key {key!r} must be a plain file name (letters, digits, _ . -)")
    parts_dir = Path(parts_dir)
    final = parts_dir / f"{key}.hdf5"
    tmp = parts_dir / f"{key}.tmp"
    with h5py.File(tmp, "w") as f:
        _write_demo_group(f.create_group("demo"), arrays, compression)
        if env_args is not None:
            f.attrs["env_args"] = json.dumps(dict(env_args))
    os.replace(tmp, final)
    return final


# --------------------------------------------------------------------------- reading
def _read_demo(
    f: h5py.File, name: str, obs_keys: Sequence[str], action_key: str, extra_keys: Sequence[str]
) -> TensorDict:
    import torch
    from tensordict import TensorDict

    grp = f["data"][name]
    path = f.filename
    if action_key not in grp:
        raise DatasetError(f"{path}: data/{name} has no {action_key!r} dataset; {REDO_DEMO}")
    try:
        action = np.asarray(grp[action_key][()], dtype=np.float32)
        if action.ndim != 2:
            raise DatasetError(
                f"{path}: data/{name}/{action_key} has shape {action.shape}, expected (T, A); {REDO_DEMO}"
            )
        t = action.shape[0]
        if t == 0:
            raise DatasetError(f"{path}: data/{name} has 0 samples (an empty demo); {REDO_DEMO}")
        bad = _first_nonfinite(action)
        if bad is not None:
            raise DatasetError(
                f"{path}: data/{name}/{action_key} has a NaN/inf action at step {bad}; {REDO_DEMO}"
            )
        out: dict[str, torch.Tensor] = {"action": torch.from_numpy(action)}
        for key in obs_keys:
            if key not in grp.get("obs", {}):
                have = sorted(grp["obs"].keys()) if "obs" in grp else []
                raise DatasetError(
                    f"{path}: data/{name}/obs has no key {key!r} (has {have}); collect the dataset with "
                    "that observation, or leave the key out"
                )
            ds = grp["obs"][key]
            problem = obs_problem(key, ds.shape, ds.dtype)
            if problem is not None:
                raise DatasetError(f"{path}: data/{name}/{problem}")
            arr = ds[()]
            if arr.shape[0] != t:
                raise DatasetError(
                    f"{path}: data/{name}/obs/{key} has {arr.shape[0]} steps but {action_key} has {t}; "
                    f"{REDO_DEMO}"
                )
            bad = _first_nonfinite(arr)
            if bad is not None:
                raise DatasetError(f"{path}: data/{name}/obs/{key} has NaN/inf at step {bad}; {REDO_DEMO}")
            if arr.dtype == np.uint8 and arr.ndim == 4:
                out[key] = torch.from_numpy(np.ascontiguousarray(arr.transpose(0, 3, 1, 2)))
            else:
                out[key] = torch.from_numpy(np.asarray(arr, dtype=np.float32))
        for key in extra_keys:
            if key not in grp:
                raise DatasetError(f"{path}: data/{name} has no {key!r} dataset; {REDO_DEMO}")
            arr = np.asarray(grp[key][()])
            if arr.shape[0] != t:
                raise DatasetError(
                    f"{path}: data/{name}/{key} has {arr.shape[0]} steps but {action_key} has {t}; {REDO_DEMO}"
                )
            if key == "dones":
                val = torch.from_numpy(arr.astype(bool)).reshape(t, 1)
            elif key == "rewards":
                val = torch.from_numpy(arr.astype(np.float32)).reshape(t, 1)
            else:
                val = torch.from_numpy(arr.astype(np.float32))
            out[_RENAME.get(key, key)] = val
    except OSError as e:
        raise DatasetError(
            f"{path}: data/{name} cannot be read ({e}); the file is truncated or corrupt: re-create it"
        ) from e
    if "num_samples" in grp.attrs and int(grp.attrs["num_samples"]) != t:
        raise DatasetError(
            f"{path}: data/{name} attr num_samples={grp.attrs['num_samples']} but it has {t} steps; "
            f"{REDO_DEMO}"
        )
    td = TensorDict(out, batch_size=[t])
    td["step"] = torch.arange(t, dtype=torch.int64)
    return td


def obs_stats(
    path: str | os.PathLike, keys: Sequence[str], names: Sequence[str] | None = None
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per-dimension mean and std of low-dimensional ``obs/<key>`` over every step of ``names`` (default: all).

    Accumulated in float64 one demo at a time, so it never holds the whole dataset in memory.
    """
    with open_dataset(path) as f:
        names = demo_names(f) if names is None else list(names)
        if not names:
            raise DatasetError(f"{path}: no demos to compute observation statistics from")
        out = {}
        for key in keys:
            total, sq, n = 0.0, 0.0, 0
            for name in names:
                obs = f["data"][name]["obs"]
                if key not in obs:
                    raise DatasetError(f"{path}: {name} has no obs/{key} (have {sorted(obs.keys())})")
                x = obs[key][()].astype(np.float64).reshape(len(obs[key]), -1)
                total, sq, n = total + x.sum(0), sq + (x * x).sum(0), n + len(x)
            mean = total / n
            out[key] = (mean, np.sqrt(np.maximum(sq / n - mean * mean, 0.0)))
        return out


def _default_obs_keys(f: h5py.File, names: Sequence[str]) -> list[str]:
    grp = f["data"][names[0]]
    return sorted(grp["obs"].keys()) if "obs" in grp else []


def iter_demos(
    path: str | os.PathLike,
    obs_keys: Sequence[str] | None = None,
    *,
    action_key: str = "actions",
    split: str | Sequence[str] | None = None,
    extra_keys: Sequence[str] = ("rewards", "dones"),
) -> Iterator[tuple[str, TensorDict]]:
    """Yield ``(demo_name, TensorDict[T])`` per demonstration (images CHW uint8, proprio float32,
    ``action`` float32, ``reward`` (T, 1), ``done`` (T, 1), ``step``); keys as docs/architecture.md."""
    with open_dataset(path) as f:
        names = demo_names(f, split)
        if not names:
            raise DatasetError(f"{path}: no demonstrations (split={split!r})")
        keys = list(obs_keys) if obs_keys is not None else _default_obs_keys(f, names)
        first: tuple[str, dict[str, tuple[int, ...]]] | None = None
        for name in names:
            td = _read_demo(f, name, keys, action_key, extra_keys)
            shapes = {k: tuple(td.get(k).shape[1:]) for k in keys}
            if first is None:
                first = (name, shapes)
            for key in keys:  # demos are concatenated / stored in one buffer: per-step shapes must agree
                if shapes[key] != first[1][key]:
                    fix = (
                        "re-run `viola-rl propose --dataset PATH` so every demo has the same K"
                        if key == "proposals"
                        else "every demo must be collected with the same settings: re-collect the dataset"
                    )
                    raise DatasetError(
                        f"{path}: data/{name}/obs/{key} is {shapes[key]} per step but data/{first[0]} has "
                        f"{first[1][key]}; {fix}"
                    )
            yield name, td


def load_demos(
    path: str | os.PathLike,
    obs_keys: Sequence[str] | None = None,
    *,
    action_key: str = "actions",
    split: str | Sequence[str] | None = None,
    extra_keys: Sequence[str] = ("rewards", "dones"),
    device: torch.device | str = "cpu",
) -> TensorDict:
    """Load demonstrations into one flat TensorDict ``[N]`` with demo boundaries.

    Adds ``episode`` (int64, the demo's index in the file order, unique per demo) and ``step`` (index
    within the demo); ``obs/proposals`` becomes ``proposals``. ``obs_keys`` default: all of the first
    demo's obs keys. Missing keys, length mismatches and NaN actions raise :class:`DatasetError` naming the
    demo and key.
    """
    import torch

    parts = []
    for name, td in iter_demos(path, obs_keys, action_key=action_key, split=split, extra_keys=extra_keys):
        td["episode"] = torch.full((td.shape[0],), _demo_sort_key(name), dtype=torch.int64)
        parts.append(td)
    return torch.cat(parts, 0).to(device)
