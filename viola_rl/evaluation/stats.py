"""Paired statistics of policies evaluated on the same fixed initial states.

Evaluations here run every method on the same stored scenes, so two methods' successes are paired by scene.
The test that uses the pairing is McNemar's: only the scenes that exactly one of the two solved carry
information about which is better, and under "no difference" each such scene goes either way with
probability 1/2. With 50 scenes and rates near 0.8 the binomial standard error of one rate is about 6 points,
so differences of 5-10 points are within noise unless the discordant scenes fall one way.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from itertools import combinations
from pathlib import Path

Scene = tuple[int, int]  # (run, episode)


def read_successes(path: str | os.PathLike, variant: str, scenes: range | None = None) -> dict[Scene, bool]:
    """{(run, episode): success} of a per-episode results file (``ResultsFile``'s JSONL) for ``variant``,
    keeping the episode numbers in ``scenes`` (all when None). Read-only: a torn last line (an evaluation
    still writing, or killed mid-line) is skipped, not cut. ``table.json#eval_x.jsonl`` reads the episodes
    a committed results table keeps of that file."""
    table, sep, member = str(path).partition("#")
    if sep:
        return _table_successes(Path(table), member, variant, scenes)
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such results file (an evaluation's per-episode .jsonl)")
    out = {}
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if (
                i == len(lines) - 1
            ):  # the torn last line of an evaluation still running or killed: not counted
                break
            raise ValueError(
                f"{path}: line {i + 1} is not JSON; is this a per-episode results file?"
            ) from None
        if rec.get("type") != "episode" or rec.get("variant") != variant:
            continue
        if scenes is None or int(rec["episode"]) in scenes:
            out[(int(rec["run"]), int(rec["episode"]))] = bool(rec["success"])
    return out


def _table_successes(table: Path, member: str, variant: str, scenes: range | None) -> dict[Scene, bool]:
    """``table.json#eval_x.jsonl``: the episodes a results table JSON keeps of one results file (the form
    the former ``benchmarks/sorting_table.py`` committed), read like the file itself."""
    if not table.exists():
        raise FileNotFoundError(f"{table}: no such results table JSON")
    kept = json.loads(table.read_text()).get("episodes")
    if not isinstance(kept, dict) or member not in kept:
        have = sorted(kept) if isinstance(kept, dict) else []
        raise ValueError(f"{table} keeps no episodes of {member!r} (it keeps: {have})")
    return {
        (int(r["run"]), int(r["episode"])): bool(r["success"])
        for r in kept[member]
        if r.get("variant") == variant and (scenes is None or int(r["episode"]) in scenes)
    }


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial rate (95 % for z = 1.96); (0, 1) when n = 0."""
    if n < 0 or not 0 <= successes <= max(n, 0):
        raise ValueError(f"need 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = p + z * z / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, (centre - half) / (1 + z * z / n)), min(1.0, (centre + half) / (1 + z * z / n))


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value of ``only_a`` scenes solved by A alone against ``only_b`` by B alone:
    the probability, at 1/2 each way, of a split of the discordant scenes at least this uneven."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"discordant counts must be >= 0, got {only_a}, {only_b}")
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired_comparison(results: Mapping[str, Mapping[Scene, bool]], baseline: str | None = None) -> dict:
    """Rates of each method and, for every pair, the discordant scenes and McNemar's p, over the scenes that
    every method has (so each pair is scored on the same initial states).

    Returns ``{"scenes": [...], "methods": {name: {successes, episodes, rate, se, wilson95[, gain_points]}},
    "pairs": [{a, b, only_a, only_b, mcnemar_p}], "baseline": baseline}``; gains are in points over
    ``baseline``'s rate."""
    if not results:
        raise ValueError("no methods to compare")
    if baseline is not None and baseline not in results:
        raise ValueError(f"baseline {baseline!r} is not one of the methods {sorted(results)}")
    common = sorted(set.intersection(*(set(r) for r in results.values())))
    if not common:
        raise ValueError("the methods share no evaluated scene: nothing to compare")
    n = len(common)
    methods = {}
    for name, r in results.items():
        k = sum(bool(r[s]) for s in common)
        methods[name] = {
            "successes": k, "episodes": n, "rate": k / n,
            "se": math.sqrt(k / n * (1 - k / n) / n), "wilson95": list(wilson_interval(k, n)),
        }  # fmt: skip
    pairs = []
    for a, b in combinations(results, 2):
        only_a = sum(bool(results[a][s]) and not results[b][s] for s in common)
        only_b = sum(bool(results[b][s]) and not results[a][s] for s in common)
        pairs.append(
            {"a": a, "b": b, "only_a": only_a, "only_b": only_b, "mcnemar_p": mcnemar_exact(only_a, only_b)}
        )
    if baseline is not None:
        for m in methods.values():
            m["gain_points"] = 100 * (m["rate"] - methods[baseline]["rate"])
    return {"scenes": [list(s) for s in common], "methods": methods, "pairs": pairs, "baseline": baseline}


def pairwise_markdown(
    files: Mapping[str, str | os.PathLike],
    variants: Sequence[str],
    ranking: Sequence[str] | None = None,
    alpha: float = 0.05,
) -> tuple[str, dict]:
    """A Markdown table of every pair of methods per variant, on the scenes both have (rates, difference,
    discordant scenes, McNemar's p), and the per-variant answer to whether ``ranking`` (best first, e.g.
    ``("viola", "bc_rnn", "bc")``) holds strictly, and whether each step of it is significant (McNemar
    p < ``alpha``). ``files``: ``{method: per-episode results file}``.
    A variant is compared among the methods that have evaluated it (two at least), so a table that is still
    filling shows its pairs as they land; the ranking's verdict waits until every ranked method has it.
    Returns (markdown, {variant: comparison})."""
    rows = [
        "| Variant | A vs B | A | B | A - B (points) | only A solved | only B solved | exact McNemar p |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    out, verdicts = {}, []
    for variant in variants:
        results = {m: read_successes(f, variant) for m, f in files.items() if Path(f).exists()}
        results = {m: r for m, r in results.items() if r}  # methods that have this variant
        if len(results) < 2:
            continue
        try:
            cmp = paired_comparison(results)
        except ValueError:  # no scene in common yet
            continue
        out[variant] = cmp
        rate = {m: v["rate"] for m, v in cmp["methods"].items()}
        for p in cmp["pairs"]:
            a, b = p["a"], p["b"]
            pv = p["mcnemar_p"]
            rows.append(
                f"| {variant} | {a} vs {b} | {100 * rate[a]:.0f} % | {100 * rate[b]:.0f} % "
                f"| {100 * (rate[a] - rate[b]):+.0f} | {p['only_a']} | {p['only_b']} "
                f"| {format_p(pv)} |"
            )
        missing = [m for m in ranking or () if m not in rate]
        if missing:
            verdicts.append(
                f"- {variant}: {' > '.join(ranking)} not judged yet (waits for {', '.join(missing)})"
            )
        elif ranking:
            verdicts.append(_verdict(variant, ranking, rate, cmp, alpha))
    text = "\n".join(rows) + "\n"
    if verdicts:
        text += "\n" + "\n".join(verdicts) + "\n"
    return text, out


def _verdict(variant: str, ranking: Sequence[str], rate: Mapping[str, float], cmp: dict, alpha: float) -> str:
    """One line: does ``ranking`` hold strictly in the rates, and is each of its steps significant?"""
    p_of = {frozenset((p["a"], p["b"])): p["mcnemar_p"] for p in cmp["pairs"]}
    steps = list(zip(ranking, ranking[1:]))
    holds = all(rate[x] > rate[y] for x, y in steps)
    weak = [(x, y) for x, y in steps if not (rate[x] > rate[y] and p_of[frozenset((x, y))] < alpha)]
    if not holds:
        state = "does NOT hold"
    elif weak:
        state = (
            f"holds in the rates, not significantly (p >= {alpha:g} for "
            + ", ".join(f"{x} > {y}" for x, y in weak)
            + ")"
        )
    else:
        state = f"holds, every step significant (p < {alpha:g})"
    rates = ", ".join(f"{m} {100 * rate[m]:.0f} %" for m in ranking)
    ps = ", ".join(f"{x} vs {y} {format_p(p_of[frozenset((x, y))])}" for x, y in steps)
    return (
        f"- {variant}: {' > '.join(ranking)} {state} ({rates}; McNemar p: {ps}; {len(cmp['scenes'])} scenes)"
    )


def format_p(pv: float) -> str:
    """A p-value as the tables print it: 3 decimals, or 2 significant digits below 0.001."""
    return f"{pv:.3f}" if pv >= 0.001 else f"{pv:.1e}"
