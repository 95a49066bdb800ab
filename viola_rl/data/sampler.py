"""Sequence sampling for training: (B, T) windows of consecutive steps, left-padded at episode starts.

Built on TorchRL's replay buffer: ``TensorDictReplayBuffer`` + ``LazyTensorStorage`` (in RAM) or
``LazyMemmapStorage`` (memory-mapped, for datasets larger than RAM) + a :class:`SliceSampler` subclass.

Why a subclass: TorchRL 0.15's ``SliceSampler(span=(True, False), strict_length=False,
output_layout="batch_time")`` does sample windows that start before an episode (it shortens them), but
it pads short windows on the RIGHT by repeating their last real step. VIOLA (like robomimic) needs each
window to end at the sampled step with the missing history on the LEFT, filled with the episode's first
frame. :class:`EpisodeStartSliceSampler` moves the padding to the left by rewriting the sampled storage
indices (cheap: no data is copied twice), and picks episodes with probability proportional to their
length, so every step is equally likely to end a window (robomimic samples uniformly over steps; the
stock sampler picks episodes uniformly, which over-samples short demonstrations).

Data-parallel runs (``viola_rl.distributed``): with ``shard=(rank, world_size)`` every rank's sampler draws
the same global batch of ``world_size * batch_size`` windows from a generator seeded alike on every rank,
and keeps rows ``rank * batch_size`` to ``(rank + 1) * batch_size``: the ranks train on disjoint draws, and
the global batch of a step is the same whatever the number of ranks. Only indices are drawn for the whole
batch; each rank gathers the data of its own windows. On CUDA, batches are gathered into pinned host memory
and copied with ``non_blocking=True``.
"""

from __future__ import annotations

import logging
import os
import queue
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SliceSampler

from viola_rl.data.hdf5 import DatasetError, _demo_sort_key, iter_demos, open_dataset

log = logging.getLogger(__name__)

__all__ = ["EpisodeStartSliceSampler", "SequenceDataset"]

_MASK = ("collector", "mask")


class EpisodeStartSliceSampler(SliceSampler):
    """A ``SliceSampler`` returning ``(B, T)`` windows that end at a uniformly drawn step, left-padded at
    episode starts by repeating the first frame; ``("collector", "mask")`` is False on padded steps.

    Args:
        slice_len: window length T.
        traj_key: the storage key holding episode ids.
        shard: ``(rank, world_size)``: draw ``world_size`` times the asked windows and return the rank's
            contiguous share of them (every rank's generator must be in the same state).

    Seed it through the replay buffer (``TensorDictReplayBuffer(generator=...)``), which sets ``_rng``.
    """

    def __init__(
        self, slice_len: int = 10, *, traj_key: str = "episode", shard: tuple[int, int] = (0, 1)
    ) -> None:
        rank, world = shard
        if not 0 <= rank < world:
            raise ValueError(f"shard=(rank, world_size) needs 0 <= rank < world_size, got {shard}")
        super().__init__(
            slice_len=slice_len,
            traj_key=traj_key,
            span=(True, False),
            strict_length=False,
            output_layout="batch_time",
            cache_values=True,
            init_key=None,
            truncated_key=None,
        )
        self.slice_len = slice_len
        self.shard = (int(rank), int(world))

    def _sample_slices(
        self, lengths, start_idx, stop_idx, seq_length, num_slices, storage_length, traj_idx=None, *, storage
    ):
        if traj_idx is None:  # length-weighted episode choice = uniform over window end steps
            traj_idx = torch.multinomial(lengths.double(), num_slices, replacement=True, generator=self._rng)
        return super()._sample_slices(
            lengths, start_idx, stop_idx, seq_length, num_slices, storage_length, traj_idx, storage=storage
        )

    def sample(self, storage, batch_size: int) -> tuple[Any, dict]:
        rank, world = self.shard
        index, info = super().sample(storage, batch_size * world)
        if world > 1:  # the rank's rows of the global batch (index and info are (B * world, T, ...))
            rows = slice(rank * (batch_size // self.slice_len), (rank + 1) * (batch_size // self.slice_len))
            index = tuple(i[rows] for i in index)
            info = {k: (v[rows] if torch.is_tensor(v) and v.ndim >= 2 else v) for k, v in info.items()}
        mask = info.get(_MASK)
        t = self.slice_len
        if mask is None:  # not emitted by this torchrl version when no window is short: all real
            mask = torch.ones(index[0].shape, dtype=torch.bool, device=index[0].device)
        n_real = mask.sum(-1, keepdim=True)  # (B, 1): real steps are at positions 0..n_real-1 (right pad)
        pos = torch.arange(t, device=mask.device)[None, :]
        src = (pos - (t - n_real)).clamp_min(0)  # left pad: position p takes real step p - (T - n_real), >= 0
        index = tuple(i.gather(1, src.to(i.device)) for i in index)
        new_info = {key: val for key, val in info.items() if key != _MASK}
        new_info[_MASK] = pos >= (t - n_real)
        return index, new_info


class SequenceDataset:
    """Windows of ``seq_len`` steps from a robomimic-layout HDF5 file (or a flat TensorDict), as (B, T)
    TensorDicts with ``mask`` (B, T) bool (True = real step).

    Args:
        source: HDF5 path, or a TensorDict ``[N]`` with an ``episode`` key (e.g. from ``load_demos``).
        obs_keys: observation keys to load (default: all in the file).
        split: ``"train"``, ``"valid"`` (from ``mask/``), a list of demo names, or None (all).
        seq_len: window length T (the paper's: 10, docs/model.md).
        batch_size: number of windows B per batch.
        storage: ``"memory"`` (``LazyTensorStorage``) or ``"memmap"`` (``LazyMemmapStorage``, files in a
            fresh sub-folder of ``scratch_dir``, removed by :meth:`close`).
        transform: optional callable applied to each (B, T) batch (e.g. ``make_augmentation()``).
        device: device of the returned batches.
        prefetch: number of batches prepared ahead by TorchRL's buffer threads (0 = none).
        seed: seed of the sampling generator (None: torch's global RNG).
        shard: ``(rank, world_size)`` of a data-parallel run: ``batch_size`` is this rank's share of a
            global batch of ``world_size * batch_size`` windows (needs ``seed``, the same on every rank).
    """

    def __init__(
        self,
        source: str | os.PathLike | TensorDictBase,
        obs_keys: Sequence[str] | None = None,
        *,
        split: str | Sequence[str] | None = None,
        seq_len: int = 10,
        batch_size: int = 16,
        storage: str = "memory",
        scratch_dir: str | os.PathLike | None = None,
        transform: Callable[[TensorDictBase], TensorDictBase] | None = None,
        device: torch.device | str = "cpu",
        prefetch: int = 0,
        seed: int | None = None,
        shard: tuple[int, int] = (0, 1),
    ) -> None:
        if storage not in ("memory", "memmap"):
            raise ValueError(f"storage must be 'memory' or 'memmap', got {storage!r}")
        if shard[1] > 1 and seed is None:
            raise ValueError("a sharded SequenceDataset needs a seed, the same on every rank")
        self.seq_len, self.batch_size = seq_len, batch_size
        self.transform = transform
        self._scratch: Path | None = None
        n = self._count(source, split)
        if storage == "memmap":
            base = Path(scratch_dir) if scratch_dir is not None else None
            if base is not None:
                base.mkdir(parents=True, exist_ok=True)
            # a fresh folder each time: LazyMemmapStorage raises "file already exists" on a reused one
            self._scratch = Path(tempfile.mkdtemp(prefix="viola_memmap_", dir=base))
            store = LazyMemmapStorage(n, scratch_dir=self._scratch)
        else:
            store = LazyTensorStorage(n)
        #: the sampling generator (None: torch's global RNG); a trainer checkpoints its state
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None
        self.sampler = EpisodeStartSliceSampler(seq_len, shard=shard)
        # the buffer hands its generator to the sampler (ReplayBuffer.set_rng)
        self.buffer = TensorDictReplayBuffer(
            storage=store,
            sampler=self.sampler,
            batch_size=batch_size * seq_len,
            prefetch=prefetch or None,
            generator=self.generator,
        )
        self.to(device)
        self.num_episodes = self._fill(source, obs_keys, split)
        log.info("SequenceDataset: %d episodes, %d steps (%s storage)", self.num_episodes, n, storage)

    @staticmethod
    def _count(source: str | os.PathLike | TensorDictBase, split: str | Sequence[str] | None) -> int:
        if isinstance(source, TensorDictBase):
            return source.shape[0]
        from viola_rl.data.hdf5 import demo_names

        with open_dataset(source) as f:
            names = demo_names(f, split)
            if not names:
                raise DatasetError(f"{source}: no demonstrations for split {split!r}")
            return sum(int(f["data"][n]["actions"].shape[0]) for n in names)

    def _fill(self, source, obs_keys, split) -> int:
        if isinstance(source, TensorDictBase):
            if "episode" not in source.keys():
                raise DatasetError("a TensorDict source needs an 'episode' key (int64 episode id per step)")
            self.buffer.extend(source)
            return int(torch.unique(source["episode"]).numel())
        count = 0
        for name, td in iter_demos(source, obs_keys, split=split):
            td["episode"] = torch.full((td.shape[0],), _demo_sort_key(name), dtype=torch.int64)
            self.buffer.extend(td)
            count += 1
        return count

    def to(self, device: torch.device | str) -> SequenceDataset:
        """Return batches on ``device``; for CUDA, each batch is put in pinned host memory and copied without
        blocking (as the replay buffer's ``pin_memory`` would, after the mask is in place)."""
        self.device = torch.device(device)
        return self

    def __len__(self) -> int:
        """Number of steps stored (= number of distinct windows)."""
        return len(self.buffer)

    def sample(self) -> TensorDict:
        """One (B, T) batch with ``mask``; padded steps repeat the episode's first frame."""
        td = self.buffer.sample()
        mask = td.get(_MASK)
        td = td.exclude("collector", "index")
        td.set("mask", mask)
        if self.device.type == "cuda":
            td = td.pin_memory().to(self.device, non_blocking=True)
        else:
            td = td.to(self.device)
        if self.transform is not None:
            td = self.transform(td)
        return td

    def iter_batches(self, n: int, *, prefetch: int = 0) -> Iterator[TensorDict]:
        """Yield ``n`` batches. ``prefetch > 0`` samples (and transforms) in a background thread, keeping
        up to ``prefetch`` batches ready (useful when augmentation runs on CPU next to GPU training)."""
        if prefetch <= 0:
            for _ in range(n):
                yield self.sample()
            return
        q: queue.Queue = queue.Queue(maxsize=prefetch)
        stop = threading.Event()

        def work() -> None:
            try:
                for _ in range(n):
                    if stop.is_set():
                        return
                    q.put(self.sample())
            except BaseException as e:  # surfaced in the consumer
                q.put(e)

        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        try:
            for _ in range(n):
                item = q.get()
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            while thread.is_alive():
                try:
                    q.get_nowait()
                except queue.Empty:
                    thread.join(timeout=0.05)

    def close(self) -> None:
        """Delete the memory-mapped scratch folder (if any)."""
        if self._scratch is not None:
            self.buffer.empty()
            shutil.rmtree(self._scratch, ignore_errors=True)
            self._scratch = None

    def __enter__(self) -> SequenceDataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
