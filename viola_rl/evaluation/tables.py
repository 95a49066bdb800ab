"""Results tables in the shape of the paper's Table 1, and a bar chart.

::

    viola-rl tables results/eval/*.jsonl --md results/table1.md --png results/table1.png

Reads the JSONL files of :mod:`viola_rl.evaluation.parallel` (files or folders of them), merges the episodes of
the same method and task found in several files (e.g. one file per run), and writes a Markdown table with
methods as columns and task x variant as rows, each cell ``mean +- std`` success in percent over runs (std over
runs, ``ddof=0``; a cell of one run shows its mean alone; the number of runs and episodes is given under the
table). The bar chart (:mod:`viola_rl.plots`, which needs the optional matplotlib; without it the chart is
skipped with a warning and the table still written): one group per row, one bar per method labelled with its
mean, with +- std error bars where a cell has several runs.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from viola_rl import plots
from viola_rl.args import command_parser
from viola_rl.atomic import atomic_write_text
from viola_rl.evaluation.results import ResultsFile, summarize
from viola_rl.evaluation.splits import SPLITS, require_split

__all__ = ["collect", "markdown_table", "bar_chart", "tables_main", "PAPER_METHOD_ORDER"]

log = logging.getLogger(__name__)

PAPER_METHOD_ORDER = ("BC", "BC-RNN", "VIOLA-Patch", "VIOLA")
TASK_ORDER = ("sorting", "stacking", "kitchen")
VARIANT_ORDER = ("canonical", "placement", "distractor", "camera_jitter")
VARIANT_NAMES = {
    "canonical": "Canonical",
    "placement": "Placement",
    "distractor": "Distractor",
    "camera_jitter": "Camera-Jitter",
}

Cells = dict[tuple[str, str], dict[str, dict[str, Any]]]


def _files(paths: Iterable[str | os.PathLike]) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            # not hidden files: a writer's temporary file (viola_rl.atomic) left by a killed process
            out += sorted(f for f in p.rglob("*.jsonl") if not f.name.startswith("."))
        elif p.exists():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such results file or folder")
    if not out:
        raise FileNotFoundError(f"no *.jsonl results files in {[str(p) for p in paths]}")
    return out


def _rank(value: str, order: Sequence[str]) -> tuple[int, str]:
    return (order.index(value) if value in order else len(order), value)


def collect(paths: Iterable[str | os.PathLike], split: str | None = None) -> tuple[Cells, list[str]]:
    """``({(task, variant): {method: summary}}, methods in table order)`` from results files or folders.

    ``split`` (``"test"`` for a reported table): every episode must come from that split's scenes
    (:mod:`viola_rl.evaluation.splits`); one that does not stops the table with a :class:`SplitError`."""
    grouped: dict[tuple[str, str], dict[tuple, dict]] = {}
    for path in _files(paths):
        rf = ResultsFile(path)
        if rf.header is None:
            log.warning("%s has no header line; skipped", path)
            continue
        if split is not None:
            require_split(rf.episodes, split, what=f"a {split} table ({path})")
        key = (rf.header.get("method", "?"), rf.header.get("task", "?"))
        episodes = grouped.setdefault(key, {})
        for r in rf.episodes:  # the same episode in two files (a copied file) counts once
            episodes[(r["variant"], r["run"], r["episode"], r.get("model_sha256"))] = r
    cells: Cells = {}
    for (method, task), episodes in grouped.items():
        summary = summarize(episodes.values())
        for variant, s in summary["variants"].items():
            cells.setdefault((task, variant), {})[method] = s
    methods = sorted({m for row in cells.values() for m in row}, key=lambda m: _rank(m, PAPER_METHOD_ORDER))
    return cells, methods


def _rows(cells: Cells) -> list[tuple[str, str]]:
    return sorted(cells, key=lambda tv: (_rank(tv[0], TASK_ORDER), _rank(tv[1], VARIANT_ORDER)))


def markdown_table(cells: Cells, methods: Sequence[str]) -> str:
    """Methods as columns, task x variant as rows, ``mean +- std`` success (%) over runs."""
    lines = ["| Task | Variant | " + " | ".join(methods) + " |", "|---|---|" + "---:|" * len(methods)]
    runs, episodes = set(), set()
    for task, variant in _rows(cells):
        row = cells[(task, variant)]
        best = max((row[m]["success_mean"] for m in methods if m in row), default=None)
        out = []
        for m in methods:
            if m not in row:
                out.append("-")
                continue
            s = row[m]
            text = f"{100 * s['success_mean']:.1f}"
            if len(s["runs"]) > 1:  # one run has no spread over runs: "± 0.0" would claim one
                text += f" ± {100 * s['success_std']:.1f}"
            out.append(f"**{text}**" if s["success_mean"] == best and len(row) > 1 else text)
            runs.add(len(s["runs"]))
            episodes.update(s["episodes_per_run"].values())
        lines.append(
            f"| {task.capitalize()} | {VARIANT_NAMES.get(variant, variant)} | " + " | ".join(out) + " |"
        )
    n_runs = "/".join(map(str, sorted(runs)))
    if runs == {1}:
        spread = "mean over the one run (no spread over runs to show)"
    elif 1 in runs:
        spread = "mean ± std over runs (a one-run cell shows its mean alone)"
    else:
        spread = "mean ± std over runs"
    lines += [
        "",
        f"Success rate (%), {spread}; {n_runs} run{'' if runs == {1} else 's'} of "
        f"{'/'.join(map(str, sorted(episodes)))} episodes per cell; best per row in bold.",
    ]
    return "\n".join(lines) + "\n"


def bar_chart(cells: Cells, methods: Sequence[str], path: str | os.PathLike) -> Path | None:
    """Grouped bar chart of the table (:func:`viola_rl.plots.bar_chart`): one group per task x variant, one bar
    per method labelled with its mean success (%), so a 0 % bar is told apart from a cell not evaluated, and
    +- std error bars where a cell has several runs. Returns ``path``, or None when matplotlib is not installed
    (one warning)."""
    rows = _rows(cells)
    series: dict[str, list[float | None]] = {m: [] for m in methods}
    errors: dict[str, list[float | None]] = {m: [] for m in methods}
    for row in rows:
        for m in methods:
            s = cells[row].get(m)
            series[m].append(None if s is None else 100 * s["success_mean"])
            # one run has no spread over runs to draw
            errors[m].append(100 * s["success_std"] if s is not None and len(s["runs"]) > 1 else None)
    groups = [f"{task.capitalize()}\n{VARIANT_NAMES.get(variant, variant)}" for task, variant in rows]
    spread = any(e is not None for e in sum(errors.values(), []))
    return plots.bar_chart(groups, series, path, errors=errors, ylim=(0, 100), ylabel="success (%)",
                           xlabel="task / variant" + (" (error bars: std over runs)" if spread else ""))  # fmt: skip


def tables_main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl tables``: Markdown table (Table 1 layout) + bar chart from evaluation results files."""
    p = command_parser("viola-rl tables", "Collect evaluation results files into a Table-1 style table.")
    p.add_argument("paths", nargs="+", metavar="RESULTS",
                   help="results JSONL files of viola-rl eval, or folders of them")  # fmt: skip
    p.add_argument("--md", default="results/table1.md", help="Markdown table to write")
    p.add_argument("--png", default="results/table1.png", help="bar chart to write ('' for none)")
    p.add_argument("--methods", default=None, help="comma list: columns and their order (default: all)")
    p.add_argument(
        "--split", choices=sorted(SPLITS), default="test",
        help="the split every episode must come from (test: a table reports numbers; val for a table that "
        "informs a choice)",
    )  # fmt: skip
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cells, methods = collect(args.paths, split=args.split)
    except ValueError as e:
        raise SystemExit(f"viola-rl tables: {e}") from None
    if args.methods:
        wanted = args.methods.split(",")
        unknown = [m for m in wanted if m not in methods]
        if unknown:
            raise SystemExit(f"--methods {unknown} not in the results; found: {methods}")
        methods = wanted
    table = markdown_table(cells, methods)
    atomic_write_text(args.md, table)
    if args.png:  # None without matplotlib: bar_chart has logged why, the table is written
        bar_chart(cells, methods, args.png)
    print(table)
    return 0
