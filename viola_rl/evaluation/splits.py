"""Which stored scenes may be used for what: ``val`` for choices, ``test`` for reported numbers.

Every task and variant has 3 runs of fixed initial states (``viola_envs.initial_states``). They are split:

* ``val`` = run 0. Every choice is made here: weights, hyper-parameters, sampled or greedy actions, the
  warm-up, a method's learning rate or training length.
* ``test`` = runs 1 and 2. Reported numbers only; nothing is chosen on them.

A number chosen on the scenes it reports is biased upwards by the choice, so the split is enforced where
results are read, not only documented (``docs/evaluation.md``): every episode an evaluation writes records its
``split``; :func:`require_split` refuses a table cell that would mix in episodes of another split, and
:func:`selection_episodes` refuses to hand ``test`` episodes to code that picks something.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

__all__ = [
    "SPLITS",
    "SplitError",
    "runs_of",
    "episodes_per_run",
    "split_of",
    "require_split",
    "selection_episodes",
]

#: split -> runs of stored scenes
SPLITS: dict[str, tuple[int, ...]] = {"val": (0,), "test": (1, 2)}


class SplitError(ValueError):
    """Episodes of one split used where another split's are required."""


def runs_of(split: str) -> tuple[int, ...]:
    """The runs of stored scenes that make up ``split`` (``"val"`` or ``"test"``)."""
    try:
        return SPLITS[split]
    except KeyError:
        raise ValueError(f"unknown split {split!r}; expected one of {sorted(SPLITS)}") from None


def episodes_per_run(total: int, split: str) -> int:
    """Scenes to play in each run of ``split`` so that ``total`` episodes are shared out over its runs (rounded
    up: 50 on ``test`` is scenes 0-24 of runs 1 and 2)."""
    return -(-int(total) // len(runs_of(split)))


def split_of(run: int) -> str:
    """The split a run of stored scenes belongs to."""
    for name, runs in SPLITS.items():
        if int(run) in runs:
            return name
    raise ValueError(f"run {run!r} is in no split (runs: {dict(SPLITS)})")


def _episode_split(rec: dict[str, Any]) -> str:
    """An episode's split: the one it recorded, checked against its run (a record of an older evaluation
    has none and gets its run's)."""
    from_run = split_of(rec["run"])
    recorded = rec.get("split", from_run)
    if recorded != from_run:
        raise SplitError(
            f"episode {rec.get('variant')}/run {rec['run']}/ep {rec.get('episode')} records split "
            f"{recorded!r} but run {rec['run']} is in {from_run!r}: the file was written under another split "
            "definition; re-evaluate it"
        )
    return recorded


def require_split(episodes: Iterable[dict[str, Any]], split: str, what: str = "this table") -> list[dict]:
    """The episodes, all of ``split``; a :class:`SplitError` naming the first stray one otherwise."""
    runs_of(split)
    out = list(episodes)
    for rec in out:
        got = _episode_split(rec)
        if got != split:
            raise SplitError(
                f"{what} takes {split!r} episodes (runs {list(SPLITS[split])}) only, but got a {got!r} one "
                f"({rec.get('variant')}, run {rec['run']}, episode {rec.get('episode')}); "
                f"evaluate on --split {split} (viola-rl eval) or leave that file out"
            )
    return out


def selection_episodes(episodes: Iterable[dict[str, Any]], what: str = "a choice") -> list[dict]:
    """Episodes that code choosing something (weights, settings, a checkpoint) may read: ``val`` only."""
    return require_split(episodes, "val", what=f"{what} (choices are made on val scenes)")


def runs_for(split: str | None, runs: Sequence[int] | None) -> list[int]:
    """The runs an evaluation covers: a split's, or explicit ones (``None`` and ``None``: val)."""
    if split is not None and runs is not None:
        wanted = set(runs_of(split))
        if not set(runs) <= wanted:
            raise ValueError(f"runs {list(runs)} are not all in split {split!r} (runs {sorted(wanted)})")
        return list(runs)
    if split is not None:
        return list(runs_of(split))
    return list(runs) if runs is not None else list(SPLITS["val"])
