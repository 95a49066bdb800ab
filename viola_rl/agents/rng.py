"""Random-number-generator state as checkpoint data: capture, restore, and seeded blocks.

Exact resumption (trainer ``last.pt``, online fine-tuning checkpoints) needs every RNG a run draws from put back
as it was: torch's, CUDA's, numpy's, Python's and any private ``torch.Generator`` of a sampler or augmentation.
The states are stored as tensors so that ``torch.load(weights_only=True)`` reads the checkpoint.
"""

from __future__ import annotations

import contextlib
import math
import random
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch

from viola_rl.distributed import rank_seed

__all__ = [
    "get_rng_state",
    "restore_rng_state",
    "seed_all",
    "seeded",
    "set_global_rng_state",
    "set_rng_state",
]


def get_rng_state(generators: Sequence[torch.Generator] = ()) -> dict[str, Any]:
    """Torch, CUDA, numpy, Python and ``generators``' RNG states, all as tensors (weights_only-loadable)."""
    np_state = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
        "numpy_meta": torch.tensor([np_state[2], np_state[3]], dtype=torch.int64),
        "numpy_gauss": torch.tensor([np_state[4]], dtype=torch.float64),
        "python": torch.tensor([py_version, *py_internal], dtype=torch.int64),
        "python_gauss": torch.tensor([math.nan if py_gauss is None else py_gauss], dtype=torch.float64),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = list(torch.cuda.get_rng_state_all())
    state["generators"] = [g.get_state() for g in generators]
    return state


def set_rng_state(state: dict[str, Any], generators: Sequence[torch.Generator] = ()) -> None:
    """Inverse of :func:`get_rng_state` (``generators`` in the same order)."""
    set_global_rng_state(state)
    saved = state.get("generators", [])
    if len(saved) != len(generators):
        raise ValueError(f"checkpoint has {len(saved)} generator states, this run has {len(generators)}")
    for g, s in zip(generators, saved):
        g.set_state(s)


def set_global_rng_state(state: dict[str, Any]) -> None:
    """Torch's, CUDA's, numpy's and Python's RNG states from :func:`get_rng_state` (not the private
    generators')."""
    torch.set_rng_state(state["torch"])
    meta = state["numpy_meta"].tolist()
    np.random.set_state(
        (
            "MT19937",
            state["numpy_keys"].numpy().astype(np.uint32),
            meta[0],
            meta[1],
            float(state["numpy_gauss"]),
        )
    )
    py = state["python"].tolist()
    gauss = float(state["python_gauss"])
    random.setstate((py[0], tuple(py[1:]), None if math.isnan(gauss) else gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_all(seed: int) -> None:
    """Seed torch's (and CUDA's), numpy's and Python's global RNGs with ``seed``."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def restore_rng_state(
    state: dict[str, Any],
    generators: Sequence[torch.Generator],
    rank: int | None,
    world_size: int,
    seed: int,
    step: int,
) -> None:
    """The RNG states of a trainer checkpoint ``state`` for rank ``rank`` of ``world_size`` (None: a plain
    process) resuming at ``step``: exact when the checkpoint was written by as many ranks (or by a plain
    process, for a plain process); otherwise the shared sampling generators continue where they were when
    their number matches (fresh from ``seed`` and ``step`` when not) and each rank's own streams start again
    from :func:`viola_rl.distributed.rank_seed`."""
    ranks = state.get("rank_rng")
    if rank is None and ranks is None:
        set_rng_state(state["rng"], generators)
        return
    saved = state["rng"].get("generators", [])
    if len(saved) == len(generators):
        for g, s in zip(generators, saved):
            g.set_state(s)
    else:  # a plain checkpoint in a torchrun job, or the reverse
        for i, g in enumerate(generators):
            g.manual_seed(rank_seed(seed, 2**16 + i, step))
    if rank is None:
        set_global_rng_state(state["rng"])  # rank 0's
    elif ranks is not None and len(ranks) == world_size:
        set_global_rng_state(ranks[rank])
    else:
        seed_all(rank_seed(seed, rank, step))


@contextlib.contextmanager
def seeded(seed: int, generators: Sequence[torch.Generator] = ()) -> Iterator[None]:
    """Run a block with every RNG seeded to ``seed``, then put the previous states back."""
    saved = get_rng_state(generators)
    try:
        seed_all(seed)
        for g in generators:
            g.manual_seed(seed)
        yield
    finally:
        set_rng_state(saved, generators)
