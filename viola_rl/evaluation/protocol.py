"""The results protocol: how every method is tuned, and how a reported cell is summarised over training seeds.

Written down in ``docs/evaluation.md``; this module is its code, used by ``benchmarks/task_table.py``.

Tuning (the same procedure and budget for every method). Each learning rate of :attr:`TuningGrid.lrs` gets one
training run of :attr:`TuningGrid.steps` optimiser steps (cosine schedule to that length) with training seed
:attr:`TuningGrid.seed`; its weights are kept every :attr:`TuningGrid.snapshot_every` steps
(``TrainConfig.snapshot_every``) and each snapshot is scored by its loss on the dataset's held-out demos
(``mask/valid``, the same fixed windows for every candidate). The candidate ``(lr, step)`` with the lowest
held-out loss is the method's setting: its learning rate, and its training length (the run's schedule,
stopped at that step). No rollout and no stored scene is used, so the choice cannot have seen ``test``.
Training seed :attr:`TuningGrid.seed` of the chosen setting is that tuning run's snapshot; every other seed
trains the same run with its own seed and keeps the snapshot at the chosen step.

Reported cells. A (method, variant) cell holds, per training seed, the success rate over its ``test``
episodes; the cell is ``mean +- std`` over seeds (population std, ``ddof=0``, as the other tables here).
Methods are compared with paired tests over the pooled scenes: episode ``(run, e)`` of seed ``s`` of one
method is paired with the same episode and seed of the other, and McNemar's exact test is run on the
discordant pairs (:func:`viola_rl.evaluation.stats.mcnemar_exact`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import combinations
from typing import Any

import numpy as np

from viola_rl.evaluation.splits import require_split
from viola_rl.evaluation.stats import mcnemar_exact, wilson_interval

__all__ = [
    "TuningGrid",
    "Candidate",
    "choose",
    "seed_cells",
    "pooled_pairs",
]


@dataclass(frozen=True)
class TuningGrid:
    """The candidates every method is tuned over (see the module docstring)."""

    lrs: tuple[float, ...] = (3e-4, 1e-3)
    steps: int = 4000
    snapshot_every: int = 1000
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.lrs or any(lr <= 0 for lr in self.lrs):
            raise ValueError(f"TuningGrid.lrs must be positive learning rates, got {self.lrs!r}")
        if self.snapshot_every < 1 or self.steps < self.snapshot_every or self.steps % self.snapshot_every:
            raise ValueError(
                f"TuningGrid.steps={self.steps} must be a positive multiple of snapshot_every="
                f"{self.snapshot_every}"
            )

    @property
    def candidate_steps(self) -> list[int]:
        return list(range(self.snapshot_every, self.steps + 1, self.snapshot_every))

    def to_dict(self) -> dict[str, Any]:
        return {"lrs": list(self.lrs), "steps": self.steps, "snapshot_every": self.snapshot_every,
                "seed": self.seed}  # fmt: skip


@dataclass(frozen=True)
class Candidate:
    lr: float
    step: int
    heldout_loss: float


def choose(candidates: Iterable[Candidate], grid: TuningGrid) -> Candidate:
    """The candidate with the lowest held-out loss; every ``(lr, step)`` of ``grid`` must be there (a choice
    over part of the grid would not be the procedure every other method got)."""
    cands = list(candidates)
    have = {(c.lr, c.step) for c in cands}
    missing = [(lr, s) for lr in grid.lrs for s in grid.candidate_steps if (lr, s) not in have]
    if missing:
        raise ValueError(f"tuning is missing candidates (lr, step) {missing}: finish their runs first")
    bad = [c for c in cands if not math.isfinite(c.heldout_loss)]
    if bad:
        raise ValueError(f"candidates with a non-finite held-out loss: {bad}")
    # ties (rare with float losses) go to the shorter run, then the smaller lr: the cheaper setting
    return min(cands, key=lambda c: (c.heldout_loss, c.step, c.lr))


def seed_cells(
    episodes_by_seed: Mapping[int, Iterable[Mapping[str, Any]]], split: str = "test"
) -> dict[str, dict[str, Any]]:
    """One method's cells: ``{variant: {"seeds": {seed: rate}, "episodes": {seed: n}, "mean", "std",
    "pooled": {successes, episodes, wilson95}}}``. Every episode must be of ``split``."""
    by_variant: dict[str, dict[int, list[bool]]] = {}
    for seed, episodes in episodes_by_seed.items():
        for rec in require_split(episodes, split, what=f"a {split} cell (seed {seed})"):
            by_variant.setdefault(rec["variant"], {}).setdefault(int(seed), []).append(bool(rec["success"]))
    out = {}
    for variant, seeds in by_variant.items():
        rates = {s: float(np.mean(v)) for s, v in sorted(seeds.items())}
        k = sum(sum(v) for v in seeds.values())
        n = sum(len(v) for v in seeds.values())
        out[variant] = {
            "seeds": rates,
            "episodes": {s: len(v) for s, v in sorted(seeds.items())},
            "mean": float(np.mean(list(rates.values()))),
            "std": float(np.std(list(rates.values()))),
            "pooled": {"successes": k, "episodes": n, "wilson95": list(wilson_interval(k, n))},
        }
    return out


Key = tuple[int, int, int]  # (seed, run, episode)


def _outcomes(episodes_by_seed: Mapping[int, Iterable[Mapping[str, Any]]], variant: str) -> dict[Key, bool]:
    return {
        (int(seed), int(r["run"]), int(r["episode"])): bool(r["success"])
        for seed, eps in episodes_by_seed.items()
        for r in eps
        if r["variant"] == variant
    }


@dataclass
class PairResult:
    a: str
    b: str
    pairs: int
    rate_a: float
    rate_b: float
    only_a: int
    only_b: int
    p: float
    seeds: list[int] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def pooled_pairs(
    methods: Mapping[str, Mapping[int, Iterable[Mapping[str, Any]]]], variant: str, order: Sequence[str]
) -> list[PairResult]:
    """McNemar over the pooled (seed, run, episode) pairs of every two methods that share some for
    ``variant`` (methods in ``order``; a pair is scored only on the keys both have)."""
    outcomes = {m: _outcomes(methods[m], variant) for m in order if m in methods}
    out = []
    for a, b in combinations([m for m in order if outcomes.get(m)], 2):
        common = sorted(set(outcomes[a]) & set(outcomes[b]))
        if not common:
            continue
        only_a = sum(outcomes[a][k] and not outcomes[b][k] for k in common)
        only_b = sum(outcomes[b][k] and not outcomes[a][k] for k in common)
        out.append(
            PairResult(
                a, b, len(common),
                float(np.mean([outcomes[a][k] for k in common])),
                float(np.mean([outcomes[b][k] for k in common])),
                only_a, only_b, mcnemar_exact(only_a, only_b), sorted({k[0] for k in common}),
            )
        )  # fmt: skip
    return out
