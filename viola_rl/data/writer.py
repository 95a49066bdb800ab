"""Crash-safe, resumable assembly of a robomimic-layout dataset from per-demo shards.

HDF5 files can be corrupted when a process dies mid-write, so the main file is never written
incrementally. :class:`DemoWriter` writes every finished demonstration as its own small HDF5 shard in
``<path>.parts/`` (:func:`~viola_rl.data.hdf5.write_shard`: a temporary name, then ``os.replace``), and
:meth:`DemoWriter.finalize` assembles the main file from the shards into ``<path>.tmp`` and
``os.replace``s it into place. A SIGKILL at any moment leaves either no main file or a complete one;
resuming counts the shards. A full disk or a read-only folder raises :class:`~viola_rl.atomic.OutputError`
(one line naming the file) and leaves no partial file under the final name.

One writer per dataset: the writer holds :class:`~viola_rl.atomic.OutputLock` on ``<path>.lock`` from its
creation to the end of :meth:`DemoWriter.finalize`, so a second collector aimed at the same file is refused
with a message naming the first, instead of both assembling (and deleting) the same shards.

Assembly is also where the ``mask/train`` / ``mask/valid`` splits are decided and where training demos
get their one colour-jitter draw (see :meth:`DemoWriter.finalize`).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from viola_rl.atomic import OutputLock, as_output_error, atomic_path, remove_stale_temporaries
from viola_rl.data.hdf5 import DatasetError, open_dataset, write_shard

log = logging.getLogger(__name__)

__all__ = ["DemoWriter"]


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
        self.lock = OutputLock(self.path, "another writer of this dataset (a collector?)").acquire()
        try:
            self.parts_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise (as_output_error(e, self.parts_dir) or e) from e
        for leftover in self.parts_dir.glob("*.tmp"):  # a shard being written when a process died
            leftover.unlink()
        tmp_main = Path(f"{self.path}.tmp")  # the assembly's temporary name of earlier versions
        if tmp_main.exists():
            tmp_main.unlink()
        remove_stale_temporaries(self.path)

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
        try:
            return write_shard(
                self.parts_dir, key, demo, env_args=self.env_args, compression=self.compression
            )
        except Exception as e:  # h5py reports a failed write as OSError or RuntimeError
            for leftover in self.parts_dir.glob(f"{key}.tmp"):
                leftover.unlink()
            err = as_output_error(e, self.parts_dir / f"{key}.hdf5")
            if err is None:
                raise
            raise err from e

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
        env_args = self.env_args
        names: list[str] = []
        total = 0
        with atomic_path(self.path) as tmp:  # a failed or killed assembly leaves no file under the final name
            with h5py.File(tmp, "w") as dst:
                data = dst.create_group("data")
                for i, key in enumerate(keys):
                    name = f"demo_{i}"
                    with open_dataset(self.parts_dir / f"{key}.hdf5") as src:
                        src.copy(src["demo"], data, name=name)
                        if env_args is None and "env_args" in src.attrs:
                            env_args = json.loads(src.attrs["env_args"])
                    if color_aug and not _held_out(i, valid_every):
                        _jitter_demo(data[name], seed=seed, index=i, image_keys=image_keys)
                    total += int(data[name].attrs["num_samples"])
                    names.append(name)
                data.attrs["total"] = total
                data.attrs["env_args"] = json.dumps(env_args or {})
                valid = [n for i, n in enumerate(names) if _held_out(i, valid_every)]
                train = [n for i, n in enumerate(names) if not _held_out(i, valid_every)]
                dst.create_dataset("mask/train", data=np.array(train, dtype="S"))
                dst.create_dataset("mask/valid", data=np.array(valid, dtype="S"))
        if not keep_parts:
            shutil.rmtree(self.parts_dir, ignore_errors=True)
        self.lock.release()
        log.info("wrote %s: %d demos, %d samples", self.path, len(names), total)
        return self.path


def _held_out(index: int, valid_every: int) -> bool:
    """Whether demo ``index`` goes to ``mask/valid`` (and keeps its original colours): every ``valid_every``-th."""
    return valid_every > 0 and index % valid_every == valid_every - 1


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
