"""Paired comparison of policies evaluated on the same fixed scenes (per-episode results files).

    python benchmarks/paired_eval.py bc=outputs/x/before.jsonl awr=outputs/x/after_awr.jsonl \
        fbc=outputs/x/after_fbc.jsonl --baseline bc --scenes 50:100 --out results/paired

Every argument ``name=path`` is a results file of ``viola-rl eval`` / ``evaluate_parallel`` (one JSONL line
per episode, keyed by variant, run and episode), or ``table.json#eval_x.jsonl``: the episodes a committed
results table keeps of such a file (the JSON of a table such as ``results/sorting_table_cpu.json``). Only the episodes that every
file has are compared (within ``--scenes``, ``start:stop`` of the episode index, and ``--variant``), so each
pair of methods is scored on the same initial states. Per method: successes, rate, its binomial standard error and a 95 % Wilson interval.
Per pair: the scenes that only one of them solved, and the exact two-sided McNemar p-value (a binomial test
of those discordant scenes at 1/2), which is the test that uses the pairing; the gain over ``--baseline``.
The statistics are ``viola_rl.evaluation.stats``. Writes ``<out>.json`` and ``<out>.md`` (with the machine
and commit the report was made with; the episodes themselves ran where their files say).

``--split`` says what the comparison is for (``docs/evaluation.md``): ``val`` (run 0) when it informs a choice,
``test`` (runs 1, 2) when it reports; an episode of the other split stops it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from viola_rl.atomic import atomic_write_json, atomic_write_text
from viola_rl.evaluation.splits import SPLITS, split_of
from viola_rl.evaluation.stats import format_p, paired_comparison, read_successes
from viola_rl.hardware import machine_info, machine_line


def markdown(report: dict, title: str, note: str) -> str:
    base = report["baseline"]
    rows = [
        f"# {title}",
        "",
        f"{len(report['scenes'])} scenes common to every file; {report['selection']}.",
        "",
    ]
    rows += ["| method | successes | rate | SE | 95 % Wilson | gain over " + (base or "-") + " |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for name, m in report["methods"].items():
        gain = f"{m['gain_points']:+.0f}" if "gain_points" in m else "-"
        lo, hi = m["wilson95"]
        rows.append(
            f"| {name} | {m['successes']}/{m['episodes']} | {100 * m['rate']:.0f} % | {100 * m['se']:.1f} "
            f"| {100 * lo:.0f}-{100 * hi:.0f} % | {gain} |"
        )
    rows += [
        "",
        "| pair | solved only by the first | only by the second | exact McNemar p |",
        "|---|---|---|---|",
    ]
    for p in report["pairs"]:
        rows.append(f"| {p['a']} vs {p['b']} | {p['only_a']} | {p['only_b']} | {format_p(p['mcnemar_p'])} |")
    rows += ["", "Files:", ""] + [f"- {k}: `{v}`" for k, v in report["files"].items()]
    m = report["machine"]
    rows += ["", f"Report made at commit `{m['git_commit']}`; {machine_line(m)}."]
    if note:
        rows += ["", note]
    return "\n".join(rows) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "files", nargs="+", help="name=path of per-episode results files (.jsonl, or table.json#file.jsonl)"
    )
    p.add_argument(
        "--split", choices=sorted(SPLITS), required=True,
        help="val: the comparison informs a choice (run 0 only); test: it reports (runs 1, 2 only)",
    )  # fmt: skip
    p.add_argument("--variant", default="canonical")
    p.add_argument("--scenes", default="0:1000000", help="start:stop of the episode numbers to compare")
    p.add_argument("--baseline", default=None, help="name whose rate the gains are measured from")
    p.add_argument("--title", default="Paired evaluation on fixed scenes")
    p.add_argument("--note", default="", help="free text appended to the Markdown")
    p.add_argument("--out", required=True, help="path without suffix")
    a = p.parse_args()
    try:
        start, stop = (int(x) for x in a.scenes.split(":"))
    except ValueError:
        raise SystemExit(f"--scenes must be start:stop (integers), got {a.scenes!r}") from None
    files = {}
    for item in a.files:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"expected name=path, got {item!r}")
        files[name] = path
    try:
        scenes = range(start, stop)
        results = {n: read_successes(f, a.variant, scenes) for n, f in files.items()}
        for name, res in results.items():
            stray = sorted(k for k in res if split_of(k[0]) != a.split)
            if stray:
                raise SystemExit(
                    f"{name}: {len(stray)} episodes outside the {a.split!r} split (first: run {stray[0][0]}, "
                    f"episode {stray[0][1]}); a {a.split} comparison reads runs {list(SPLITS[a.split])} only"
                )
        report = paired_comparison(results, a.baseline)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(str(e)) from None
    report.update(
        files=files, split=a.split,
        selection=f"split {a.split}, variant {a.variant}, episode numbers {start}..{stop - 1}",
        machine=machine_info(),
    )  # fmt: skip
    out = Path(a.out)
    atomic_write_json(out.with_suffix(".json"), report)
    atomic_write_text(out.with_suffix(".md"), markdown(report, a.title, a.note))
    print(markdown(report, a.title, a.note))


if __name__ == "__main__":
    main()
