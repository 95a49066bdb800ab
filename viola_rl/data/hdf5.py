"""Demonstrations in robomimic's HDF5 layout: crash-safe writer, reader, validation and ``info``.

Layout (as robomimic documents it)::

    data                      attrs: total (int, number of samples), env_args (JSON string)
    data/demo_<i>             attrs: num_samples (int), model_file (MJCF XML string)
    data/demo_<i>/obs/<key>   images (T, H, W, 3) uint8; proprio (T, D) float64 (robosuite's dtype)
    data/demo_<i>/next_obs/<key>   optional, same shapes
    data/demo_<i>/actions     (T, A) float32
    data/demo_<i>/rewards     (T,) float64
    data/demo_<i>/dones       (T,) int64
    data/demo_<i>/states      (T, S) float64 (MuJoCo flattened state, for exact replay)
    mask/train, mask/valid    arrays of demo names (bytes, e.g. b"demo_0")

robomimic casts every array it loads to float32 (images are converted later), so float64 proprio and
float32 actions are both read correctly by it.

Crash safety: HDF5 files can be corrupted when a process dies mid-write, so the main file is never
written incrementally. :class:`DemoWriter` writes every finished demonstration as its own small HDF5
shard in ``<path>.parts/`` (written to a temporary name, then ``os.replace``), and
:meth:`DemoWriter.finalize` assembles the main file from the shards into ``<path>.tmp`` and
``os.replace``s it into place. A SIGKILL at any moment leaves either no main file or a complete one;
resuming counts the shards.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

if TYPE_CHECKING:  # torch is imported lazily: collector workers only write shards and skip its import
    import torch
    from tensordict import TensorDict

log = logging.getLogger(__name__)

__all__ = [
    "DatasetError",
    "DemoWriter",
    "demo_names",
    "info",
    "info_main",
    "iter_demos",
    "load_demos",
    "obs_stats",
    "open_dataset",
    "validate",
    "write_shard",
    "write_synthetic",
]

_DEMO_RE = re.compile(r"^demo_(\d+)$")
#: keys renamed on load (everything else keeps its HDF5 name)
_RENAME = {"actions": "action", "rewards": "reward", "dones": "done", "states": "state"}


class DatasetError(ValueError):
    """A dataset file is missing, unreadable, or does not follow the expected layout."""


# --------------------------------------------------------------------------- opening / names
def open_dataset(path: str | os.PathLike, mode: str = "r") -> h5py.File:
    """Open an HDF5 file, turning h5py's low-level errors into a :class:`DatasetError` naming the file."""
    path = Path(path)
    if mode == "r" and not path.exists():
        raise DatasetError(f"dataset file {path} does not exist (collect it with `viola-rl collect`)")
    try:
        return h5py.File(path, mode)
    except OSError as e:
        raise DatasetError(
            f"cannot open {path} as HDF5 ({e}); the file is truncated or corrupt, e.g. a copy or a "
            "collection was interrupted. Re-create it (collection resumes from its .parts/ shards)."
        ) from e


def _demo_sort_key(name: str) -> int:
    m = _DEMO_RE.match(name)
    return int(m.group(1)) if m else -1


def demo_names(f: h5py.File, split: str | Sequence[str] | None = None) -> list[str]:
    """Demo names in numeric order; ``split`` = ``"train"``/``"valid"`` (from ``mask/``) or a list."""
    if "data" not in f:
        raise DatasetError(f"{f.filename}: no 'data' group; not a robomimic-layout dataset")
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
        raise DatasetError(f"{f.filename}: split refers to demos not in data/: {missing[:5]}")
    return sorted(wanted, key=_demo_sort_key)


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
    return out


def _write_demo_group(grp: h5py.Group, demo: Mapping[str, Any], compression: str | None) -> None:
    grp.attrs["num_samples"] = int(demo["actions"].shape[0])
    grp.attrs["model_file"] = demo["model_file"]
    for k in ("actions", "rewards", "dones", "states"):
        if k in demo:
            grp.create_dataset(k, data=demo[k])
    for group in ("obs", "next_obs"):
        for key, arr in demo.get(group, {}).items():
            comp = compression if arr.dtype == np.uint8 else None
            grp.create_dataset(f"{group}/{key}", data=arr, compression=comp)


class DemoWriter:
    """Crash-safe writer of a robomimic-layout dataset (see the module docstring for the design).

    Example::

        writer = DemoWriter("sorting.hdf5", env_args=env.env_args())
        writer.add({"obs": {...}, "actions": a, "rewards": r, "dones": d, "states": s, "model_file": xml})
        writer.finalize(color_aug=True, seed=0)
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        env_args: Mapping[str, Any] | None = None,
        compression: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.parts_dir = Path(f"{self.path}.parts")
        self.env_args = dict(env_args) if env_args is not None else None
        self.compression = compression
        self.parts_dir.mkdir(parents=True, exist_ok=True)
        for leftover in self.parts_dir.glob("*.tmp"):  # a shard being written when a process died
            leftover.unlink()
        tmp_main = Path(f"{self.path}.tmp")
        if tmp_main.exists():
            tmp_main.unlink()

    def keys(self) -> list[str]:
        """Keys of the completed shards, sorted."""
        return sorted(p.stem for p in self.parts_dir.glob("*.hdf5"))

    def __len__(self) -> int:
        return len(self.keys())

    def add(self, demo: Mapping[str, Any], key: str | None = None) -> Path:
        """Write one finished demonstration as shard ``<key>.hdf5`` (atomically). Returns its path.

        ``key`` orders the shards in the final file (default: the next free ``part_<n>``).
        """
        key = key if key is not None else f"part_{len(self):08d}"
        return write_shard(self.parts_dir, key, demo, env_args=self.env_args, compression=self.compression)

    def finalize(
        self,
        *,
        keys: Sequence[str] | None = None,
        color_aug: bool = False,
        seed: int = 0,
        valid_every: int = 10,
        image_keys: Sequence[str] | None = None,
        keep_parts: bool = False,
    ) -> Path:
        """Assemble shards (``keys``, default all, in order) into the main file, atomically.

        ``demo_<i>`` is the i-th key. With ``color_aug`` every demo except each ``valid_every``-th
        (``i % valid_every == valid_every - 1``) gets one colour-jitter draw (0.3, 0.3, 0.3, hue 0.05),
        seeded by ``(seed, i)``, applied to the whole episode and every image key (TASKS.md). Those same
        un-jittered demos form ``mask/valid``; the rest ``mask/train``.
        """
        keys = list(keys) if keys is not None else self.keys()
        if not keys:
            raise DatasetError(f"no demonstrations in {self.parts_dir} to assemble")
        tmp = Path(f"{self.path}.tmp")
        env_args = self.env_args
        names: list[str] = []
        total = 0
        with h5py.File(tmp, "w") as dst:
            data = dst.create_group("data")
            for i, key in enumerate(keys):
                name = f"demo_{i}"
                with open_dataset(self.parts_dir / f"{key}.hdf5") as src:
                    src.copy(src["demo"], data, name=name)
                    if env_args is None and "env_args" in src.attrs:
                        env_args = json.loads(src.attrs["env_args"])
                held_out = valid_every > 0 and i % valid_every == valid_every - 1
                if color_aug and not held_out:
                    _jitter_demo(data[name], seed=seed, index=i, image_keys=image_keys)
                total += int(data[name].attrs["num_samples"])
                names.append(name)
            data.attrs["total"] = total
            data.attrs["env_args"] = json.dumps(env_args or {})
            valid = [n for i, n in enumerate(names) if valid_every > 0 and i % valid_every == valid_every - 1]
            train = [n for n in names if n not in set(valid)]
            dst.create_dataset("mask/train", data=np.array(train, dtype="S"))
            dst.create_dataset("mask/valid", data=np.array(valid, dtype="S"))
        os.replace(tmp, self.path)
        if not keep_parts:
            shutil.rmtree(self.parts_dir, ignore_errors=True)
        log.info("wrote %s: %d demos, %d samples", self.path, len(names), total)
        return self.path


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


def _jitter_demo(grp: h5py.Group, *, seed: int, index: int, image_keys: Sequence[str] | None) -> None:
    import torch

    from viola_rl.data.augment import color_jitter, sample_jitter_params

    gen = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(index))
    params = sample_jitter_params(1, generator=gen)[0]
    order = torch.randperm(4, generator=gen).tolist()
    for group in ("obs", "next_obs"):
        if group not in grp:
            continue
        for key, ds in grp[group].items():
            if (image_keys is not None and key not in image_keys) or ds.dtype != np.uint8 or ds.ndim != 4:
                continue
            imgs = torch.from_numpy(ds[()]).permute(0, 3, 1, 2)
            ds[...] = color_jitter(imgs, params, order).permute(0, 2, 3, 1).numpy()


# --------------------------------------------------------------------------- reading
def _read_demo(
    f: h5py.File, name: str, obs_keys: Sequence[str], action_key: str, extra_keys: Sequence[str]
) -> TensorDict:
    import torch
    from tensordict import TensorDict

    grp = f["data"][name]
    path = f.filename
    if action_key not in grp:
        raise DatasetError(f"{path}: data/{name} has no {action_key!r} dataset")
    try:
        action = np.asarray(grp[action_key][()], dtype=np.float32)
        t = action.shape[0]
        if not np.isfinite(action).all():
            bad = int(np.argwhere(~np.isfinite(action))[0, 0])
            raise DatasetError(f"{path}: data/{name}/{action_key} has a NaN/inf action at step {bad}")
        out: dict[str, torch.Tensor] = {"action": torch.from_numpy(action)}
        for key in obs_keys:
            if key not in grp.get("obs", {}):
                have = sorted(grp["obs"].keys()) if "obs" in grp else []
                raise DatasetError(f"{path}: data/{name}/obs has no key {key!r} (has {have})")
            arr = grp["obs"][key][()]
            if arr.shape[0] != t:
                raise DatasetError(
                    f"{path}: data/{name}/obs/{key} has {arr.shape[0]} steps but {action_key} has {t}"
                )
            if arr.dtype == np.uint8 and arr.ndim == 4:
                out[key] = torch.from_numpy(np.ascontiguousarray(arr.transpose(0, 3, 1, 2)))
            else:
                out[key] = torch.from_numpy(np.asarray(arr, dtype=np.float32))
        for key in extra_keys:
            if key not in grp:
                raise DatasetError(f"{path}: data/{name} has no {key!r} dataset")
            arr = np.asarray(grp[key][()])
            if arr.shape[0] != t:
                raise DatasetError(
                    f"{path}: data/{name}/{key} has {arr.shape[0]} steps but {action_key} has {t}"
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
            f"{path}: data/{name} cannot be read ({e}); the file is truncated or corrupt"
        ) from e
    if "num_samples" in grp.attrs and int(grp.attrs["num_samples"]) != t:
        raise DatasetError(
            f"{path}: data/{name} attr num_samples={grp.attrs['num_samples']} but it has {t} steps"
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
        for name in names:
            yield name, _read_demo(f, name, keys, action_key, extra_keys)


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


# --------------------------------------------------------------------------- validation / info
@dataclass
class _Summary:
    demos: list[str] = field(default_factory=list)
    samples: int = 0
    lengths: list[int] = field(default_factory=list)
    keys: dict[str, tuple[tuple[int, ...], str]] = field(default_factory=dict)
    action_min: np.ndarray | None = None
    action_max: np.ndarray | None = None
    problems: list[str] = field(default_factory=list)
    attrs: dict[str, Any] = field(default_factory=dict)


def _check_demo(grp: h5py.Group, name: str, s: _Summary, obs_keys: Sequence[str] | None) -> None:
    if "actions" not in grp:
        s.problems.append(f"data/{name}: no 'actions'")
        return
    act = grp["actions"][()]
    t = act.shape[0]
    s.lengths.append(t)
    s.samples += t
    if not np.isfinite(act).all():
        s.problems.append(f"data/{name}/actions: NaN/inf at step {int(np.argwhere(~np.isfinite(act))[0, 0])}")
    else:
        s.action_min = act.min(0) if s.action_min is None else np.minimum(s.action_min, act.min(0))
        s.action_max = act.max(0) if s.action_max is None else np.maximum(s.action_max, act.max(0))
    if int(grp.attrs.get("num_samples", -1)) != t:
        s.problems.append(f"data/{name}: attr num_samples={grp.attrs.get('num_samples')} but actions has {t}")
    if "model_file" not in grp.attrs:
        s.problems.append(f"data/{name}: no attr model_file")
    for key in ("rewards", "dones", "states"):
        if key not in grp:
            s.problems.append(f"data/{name}: no '{key}'")
        elif grp[key].shape[0] != t:
            s.problems.append(f"data/{name}/{key}: {grp[key].shape[0]} steps, actions has {t}")
    obs = grp.get("obs")
    have = set(obs.keys()) if obs is not None else set()
    for key in obs_keys if obs_keys is not None else []:
        if key not in have:
            s.problems.append(f"data/{name}/obs: missing key {key!r}")
    for key in sorted(have):
        ds = obs[key]
        s.keys.setdefault(f"obs/{key}", (ds.shape[1:], str(ds.dtype)))
        if ds.shape[0] != t:
            s.problems.append(f"data/{name}/obs/{key}: {ds.shape[0]} steps, actions has {t}")
    s.keys.setdefault("actions", (act.shape[1:], str(act.dtype)))


def _summarise(path: str | os.PathLike, obs_keys: Sequence[str] | None = None) -> _Summary:
    s = _Summary()
    with open_dataset(path) as f:
        s.demos = demo_names(f)
        data = f["data"]
        s.attrs = {k: data.attrs[k] for k in data.attrs}
        for name in s.demos:
            try:
                _check_demo(data[name], name, s, obs_keys)
            except OSError as e:
                s.problems.append(f"data/{name}: unreadable ({e}); truncated or corrupt file")
        if not s.demos:
            s.problems.append("no demo_<i> groups in data/")
        if int(s.attrs.get("total", -1)) != s.samples:
            s.problems.append(
                f"data attr total={s.attrs.get('total')} but the demos hold {s.samples} samples"
            )
        if "env_args" not in s.attrs:
            s.problems.append("data has no attr env_args")
        else:
            try:
                json.loads(s.attrs["env_args"])
            except (TypeError, ValueError):
                s.problems.append("data attr env_args is not valid JSON")
        if "mask" not in f:
            s.problems.append("no mask/ group (train/valid splits)")
        else:
            for split in f["mask"]:
                missing = [n.decode() for n in f["mask"][split][()] if n.decode() not in data]
                if missing:
                    s.problems.append(f"mask/{split} names demos not in data/: {missing[:5]}")
    return s


def validate(
    path: str | os.PathLike, obs_keys: Sequence[str] | None = None, *, strict: bool = True
) -> list[str]:
    """Check a dataset's layout; return the problems found (raise :class:`DatasetError` if ``strict``)."""
    problems = _summarise(path, obs_keys).problems
    if problems and strict:
        raise DatasetError(f"{path} failed validation:\n  " + "\n  ".join(problems))
    return problems


def info(path: str | os.PathLike) -> str:
    """A human-readable summary: demos, samples, keys with shapes and dtypes, action range, problems."""
    s = _summarise(path)
    lines = [f"dataset: {path}", f"demos: {len(s.demos)}   samples: {s.samples}"]
    if s.lengths:
        lens = np.asarray(s.lengths)
        lines.append(f"demo length: min {lens.min()}  mean {lens.mean():.1f}  max {lens.max()}")
    env_args = s.attrs.get("env_args")
    if env_args:
        try:
            ea = json.loads(env_args)
            lines.append(
                f"env: {ea.get('env_name')}  kwargs: {json.dumps(ea.get('env_kwargs', {}), sort_keys=True)}"
            )
        except ValueError:
            pass
    with open_dataset(path) as f:
        if "mask" in f:
            lines.append("splits: " + ", ".join(f"{k}={len(f['mask'][k])}" for k in f["mask"]))
    lines.append("keys:")
    lines += [f"  {k:<36} {str(shape):<16} {dtype}" for k, (shape, dtype) in sorted(s.keys.items())]
    if s.action_min is not None:
        lines.append("action min: " + np.array2string(s.action_min, precision=3))
        lines.append("action max: " + np.array2string(s.action_max, precision=3))
    lines.append(f"problems: {len(s.problems)}")
    lines += [f"  - {p}" for p in s.problems]
    return "\n".join(lines)


def info_main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl dataset info PATH [PATH ...]``: print :func:`info`; exit code 1 if problems were found."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog="viola-rl dataset info", description=info_main.__doc__)
    parser.add_argument("paths", nargs="+", help="robomimic-layout HDF5 files")
    args = parser.parse_args(argv)
    status = 0
    for p in args.paths:
        try:
            text = info(p)
        except DatasetError as e:
            sys.stdout.write(f"{e}\n")
            status = 1
            continue
        sys.stdout.write(text + "\n")
        if not text.rstrip().endswith("problems: 0"):
            status = 1
    return status


def write_synthetic(
    path: str | os.PathLike,
    lengths: Sequence[int],
    *,
    image_size: int = 32,
    action_dim: int = 4,
    num_proposals: int = 0,
    seed: int = 0,
    color_aug: bool = False,
) -> Path:
    """Write a random robomimic-layout dataset (for tests and benchmarks of the data pipeline).

    Step ``t`` of demo ``i`` has ``robot0_joint_pos[:, 0] == 1000 * i + t`` so windows can be checked.
    """
    rng = np.random.default_rng(seed)
    writer = DemoWriter(
        path, env_args={"env_name": "synthetic", "type": 1, "env_kwargs": {"task": "synthetic"}}
    )
    for i, t in enumerate(lengths):
        joint = rng.normal(size=(t, 7))
        joint[:, 0] = 1000 * i + np.arange(t)
        obs: dict[str, np.ndarray] = {
            "agentview_image": rng.integers(0, 256, (t, image_size, image_size, 3), dtype=np.uint8),
            "robot0_eye_in_hand_image": rng.integers(0, 256, (t, image_size, image_size, 3), dtype=np.uint8),
            "robot0_joint_pos": joint,
            "robot0_gripper_qpos": rng.normal(size=(t, 2)),
        }
        if num_proposals:
            xy = rng.uniform(0, image_size / 2, (t, num_proposals, 2))
            wh = rng.uniform(2, image_size / 2, (t, num_proposals, 2))
            obs["proposals"] = np.concatenate([xy, xy + wh], -1).astype(np.float32)
            obs["proposal_scores"] = rng.uniform(size=(t, num_proposals)).astype(np.float32)
        dones = np.zeros(t, dtype=np.int64)
        dones[-1] = 1
        writer.add(
            {
                "obs": obs,
                "actions": rng.uniform(-1, 1, (t, action_dim)).astype(np.float32),
                "rewards": dones.astype(np.float64),
                "dones": dones,
                "states": rng.normal(size=(t, 10)),
                "model_file": "<mujoco/>",
            },
            key=f"demo_{i:06d}",
        )
    return writer.finalize(color_aug=color_aug, seed=seed)
