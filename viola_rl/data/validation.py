"""Checking a whole robomimic-layout file: :func:`validate`, the :func:`info` summary and its command line.

Reading a file for training (:mod:`viola_rl.data.hdf5`) raises on the first problem it meets; these walk
every demo and collect all the problems, so one run lists everything wrong with a file.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np

from viola_rl.data.hdf5 import (
    REDO_DEMO,
    DatasetError,
    demo_names,
    obs_problem,
    open_dataset,
    read_env_args,
)

__all__ = ["info", "info_main", "validate"]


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
        s.problems.append(f"data/{name}: no 'actions'; {REDO_DEMO}")
        return
    act = grp["actions"][()]
    if act.ndim != 2:
        s.problems.append(f"data/{name}/actions: shape {act.shape}, expected (T, A); {REDO_DEMO}")
        return
    t = act.shape[0]
    s.lengths.append(t)
    s.samples += t
    if t == 0:
        s.problems.append(f"data/{name}: 0 samples (an empty demo); {REDO_DEMO}")
    elif not np.isfinite(act).all():
        step = int(np.argwhere(~np.isfinite(act))[0, 0])
        s.problems.append(f"data/{name}/actions: NaN/inf at step {step}; {REDO_DEMO}")
    else:
        s.action_min = act.min(0) if s.action_min is None else np.minimum(s.action_min, act.min(0))
        s.action_max = act.max(0) if s.action_max is None else np.maximum(s.action_max, act.max(0))
    if int(grp.attrs.get("num_samples", -1)) != t:
        s.problems.append(
            f"data/{name}: attr num_samples={grp.attrs.get('num_samples')} but actions has {t}; {REDO_DEMO}"
        )
    if "model_file" not in grp.attrs:
        s.problems.append(f"data/{name}: no attr model_file (the MJCF of the demo's scene); {REDO_DEMO}")
    for key in ("rewards", "dones", "states"):
        if key not in grp:
            s.problems.append(f"data/{name}: no '{key}'; {REDO_DEMO}")
        elif grp[key].shape[0] != t:
            s.problems.append(f"data/{name}/{key}: {grp[key].shape[0]} steps, actions has {t}; {REDO_DEMO}")
    obs = grp.get("obs")
    have = set(obs.keys()) if obs is not None else set()
    for key in obs_keys if obs_keys is not None else []:
        if key not in have:
            s.problems.append(
                f"data/{name}/obs: missing key {key!r}; collect the dataset with that observation"
            )
    for key in sorted(have):
        ds = obs[key]
        s.keys.setdefault(f"obs/{key}", (ds.shape[1:], str(ds.dtype)))
        problem = obs_problem(key, ds.shape, ds.dtype)
        if problem is not None:
            s.problems.append(f"data/{name}/{problem}")
        if ds.shape[0] != t:
            s.problems.append(f"data/{name}/obs/{key}: {ds.shape[0]} steps, actions has {t}; {REDO_DEMO}")
        elif ds.dtype.kind == "f" and not np.isfinite(ds[()]).all():
            s.problems.append(f"data/{name}/obs/{key}: NaN/inf values; {REDO_DEMO}")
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
            s.problems.append("no demo_<i> groups in data/; collect demos with `viola-rl collect`")
        if int(s.attrs.get("total", -1)) != s.samples:
            s.problems.append(
                f"data attr total={s.attrs.get('total')} but the demos hold {s.samples} samples; set it to "
                f"{s.samples} (h5py: f['data'].attrs['total'] = {s.samples})"
            )
        try:
            read_env_args(f)
        except DatasetError as e:
            s.problems.append(str(e).split(": ", 1)[1])  # without the file name, as the other problems
        if "mask" not in f:
            s.problems.append(
                "no mask/ group (train/valid splits); write it with DemoWriter.finalize or `viola-rl collect`"
            )
        else:
            for split in f["mask"]:
                missing = [n.decode() for n in f["mask"][split][()] if n.decode() not in data]
                if missing:
                    s.problems.append(
                        f"mask/{split} names demos not in data/: {missing[:5]}; rewrite mask/ with the demos "
                        "that exist"
                    )
    return s


def validate(
    path: str | os.PathLike, obs_keys: Sequence[str] | None = None, *, strict: bool = True
) -> list[str]:
    """Check a dataset's layout; return the problems found (raise :class:`DatasetError` if ``strict``)."""
    problems = _summarise(path, obs_keys).problems
    if problems and strict:
        raise DatasetError(f"{path} failed validation:\n  " + "\n  ".join(problems))
    return problems


def info(path: str | os.PathLike, obs_keys: Any = None) -> str:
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
    problems = list(s.problems)  # the layout's, then what else would stop training (each listed once)
    problems += [p for p in _training_problems(path, lines, obs_keys) if p not in problems]
    lines.append(f"problems: {len(problems)}")
    lines += [f"  - {p}" for p in problems]
    return "\n".join(lines)


def _training_problems(path: str | os.PathLike, lines: list[str], obs_keys: Any) -> list[str]:
    """What would stop training (:mod:`viola_rl.data.describe`); its summary of the policy's inputs goes to
    ``lines``."""
    from viola_rl.data.describe import describe

    d = describe(path, obs_keys)
    lines += d.lines()
    return d.problems


def info_main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl dataset info --dataset PATH [PATH ...]``: print :func:`info`; exit code 1 if problems were
    found."""
    import sys

    from viola_rl.args import add_common, command_parser

    parser = command_parser(
        "viola-rl dataset info",
        "Summarise and validate robomimic-layout HDF5 datasets (exit code 1 if a problem is found).",
    )
    add_common(
        parser, "dataset",
        dataset={"required": True, "nargs": "+", "help": "robomimic-layout HDF5 file(s) to summarise"},
    )  # fmt: skip
    from viola_rl.data.describe import add_obs_key_flags, obs_keys_from_args

    add_obs_key_flags(parser)
    args = parser.parse_args(argv)
    status = 0
    for p in args.dataset:
        try:
            text = info(p, obs_keys_from_args(args, p))
        except DatasetError as e:
            sys.stdout.write(f"{e}\n")
            status = 1
            continue
        sys.stdout.write(text + "\n")
        if not text.rstrip().endswith("problems: 0"):
            status = 1
    return status
