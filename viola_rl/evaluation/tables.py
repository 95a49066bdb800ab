"""Results tables in the shape of the paper's Table 1, and a bar chart.

::

    viola-rl tables results/eval/*.jsonl --md results/table1.md --png results/table1.png

Reads the JSONL files of :mod:`viola_rl.evaluation.parallel` (files or folders of them), merges the episodes of
the same method and task found in several files (e.g. one file per run), and writes a Markdown table with
methods as columns and task x variant as rows, each cell ``mean +- std`` success in percent over runs (std over
runs, ``ddof=0``; a cell of one run shows its mean alone; the number of runs and episodes is given under the
table). The bar chart is drawn with cv2 (matplotlib is not a dependency): one group per row, one bar per
method labelled with its mean, with +- std whiskers where a cell has several runs.
"""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from viola_rl.atomic import atomic_write_image, atomic_write_text
from viola_rl.evaluation.parallel import ResultsFile, summarize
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
# BGR colours of the bars, one per method (cycled)
COLOURS = [
    (180, 119, 31),
    (14, 127, 255),
    (44, 160, 44),
    (40, 39, 214),
    (189, 103, 148),
    (75, 86, 140),
    (194, 119, 227),
]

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


def bar_chart(cells: Cells, methods: Sequence[str], path: str | os.PathLike, *, height: int = 420) -> Path:
    """Grouped bar chart PNG (cv2): one group per task x variant, one bar per method labelled with its mean
    (so a 0 % bar is told apart from a cell not evaluated), +- std whiskers where a cell has several runs."""
    import cv2

    rows = _rows(cells)
    bar_w, gap, left, top, bottom = 18, 24, 60, 30, 110
    group_w = bar_w * len(methods) + gap
    width = max(left + group_w * len(rows) + 20, 420)
    legend_h = 22 * ((len(methods) + 2) // 3)
    img = np.full((height + legend_h, width, 3), 255, np.uint8)
    plot_h = height - top - bottom
    y0 = top + plot_h  # y of 0 %
    font = cv2.FONT_HERSHEY_SIMPLEX
    for pct in range(0, 101, 20):
        y = int(y0 - plot_h * pct / 100)
        cv2.line(img, (left, y), (width - 10, y), (225, 225, 225), 1)
        cv2.putText(img, f"{pct}", (left - 34, y + 4), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, "success %", (4, top - 12), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for g, (task, variant) in enumerate(rows):
        x_g = left + gap // 2 + g * group_w
        for j, m in enumerate(methods):
            s = cells[(task, variant)].get(m)
            if s is None:
                continue
            colour = COLOURS[j % len(COLOURS)]
            x = x_g + j * bar_w
            y = int(y0 - plot_h * s["success_mean"])
            cv2.rectangle(img, (x, y), (x + bar_w - 3, y0), colour, -1)
            hi = y
            if len(s["runs"]) > 1:  # one run has no spread over runs to draw
                lo = int(y0 - plot_h * max(0.0, s["success_mean"] - s["success_std"]))
                hi = int(y0 - plot_h * min(1.0, s["success_mean"] + s["success_std"]))
                xc = x + (bar_w - 3) // 2
                cv2.line(img, (xc, lo), (xc, hi), (0, 0, 0), 1)
                cv2.line(img, (xc - 3, hi), (xc + 3, hi), (0, 0, 0), 1)
            label = f"{100 * s['success_mean']:.0f}"
            (tw, _), _ = cv2.getTextSize(label, font, 0.3, 1)
            cv2.putText(img, label, (x + (bar_w - 3 - tw) // 2, hi - 4), font, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
        for k, text in enumerate((task, VARIANT_NAMES.get(variant, variant))):
            cv2.putText(img, text, (x_g, y0 + 18 + 16 * k), font, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (left, y0), (width - 10, y0), (0, 0, 0), 1)
    for j, m in enumerate(methods):
        x, y = 10 + (j % 3) * ((width - 20) // 3), height + 16 + 22 * (j // 3)
        cv2.rectangle(img, (x, y - 10), (x + 14, y + 2), COLOURS[j % len(COLOURS)], -1)
        cv2.putText(img, m, (x + 20, y), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return atomic_write_image(path, img)


def tables_main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl tables``: Markdown table (Table 1 layout) + bar chart from evaluation results files."""
    p = argparse.ArgumentParser(
        prog="viola-rl tables", description="Collect evaluation results into Table 1."
    )
    p.add_argument("paths", nargs="+", help="results JSONL files or folders of them")
    p.add_argument("--md", default="results/table1.md", help="Markdown output")
    p.add_argument("--png", default="results/table1.png", help="bar chart output ('' for none)")
    p.add_argument("--methods", default=None, help="comma list: columns and their order (default: all)")
    p.add_argument(
        "--split", choices=sorted(SPLITS), default="test",
        help="the split every episode must come from (default test: a table reports numbers; val for a "
        "table that informs a choice)",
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
    if args.png:
        bar_chart(cells, methods, args.png)
    print(table)
    return 0
