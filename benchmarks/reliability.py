"""Every fault-injection case of ``tests/reliability`` and its outcome (issue 28's report).

    python benchmarks/reliability.py                      # all cases, slow ones included (tens of minutes)
    python benchmarks/reliability.py --pytest-args "-k 'not twenty'"
    python benchmarks/reliability.py --update --pytest-args "-k two_evaluations"

Runs ``pytest tests/reliability -m "slow or not slow"`` with a JUnit XML report, then writes
``results/reliability.json`` and ``results/reliability.md``: each case (test id and the first line of its
docstring), its outcome (passed / failed / skipped, with the reason) and its time, grouped by kind (kill -9,
disk, concurrency, malformed input), with the commit and the CPU. ``--update`` re-runs only the selected cases
and keeps the other cases of the existing report; every case records the commit and run it came from. The kill cases also record what their
harness printed (kill points, kills, the uninterrupted run's time, the no-op rerun's time).
"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import shlex
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # the test modules are imported (for their docstrings) as the package `tests`
    sys.path.insert(0, str(REPO))

from viola_rl.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from viola_rl.hardware import machine_info, machine_line  # noqa: E402

#: test module name prefix -> kind
KINDS = {
    "test_kill": "kill -9",
    "test_disk": "disk",
    "test_concurrency": "concurrency",
    "test_malformed": "malformed input",
}


def kind_of(module: str) -> str:
    name = module.rsplit(".", 1)[-1]
    return next((kind for prefix, kind in KINDS.items() if name.startswith(prefix)), "other")


def doc_line(module: str, name: str) -> str:
    """First line of the test function's docstring (empty when it has none or does not import)."""
    try:
        func = getattr(importlib.import_module(module), name.split("[", 1)[0])
    except (ImportError, AttributeError):
        return ""
    doc = (func.__doc__ or "").strip()
    return doc.splitlines()[0].strip() if doc else ""


def parse_junit(path: Path) -> list[dict[str, Any]]:
    cases = []
    for tc in ET.parse(path).getroot().iter("testcase"):
        module, name = tc.get("classname", ""), tc.get("name", "")
        outcome, why = "passed", ""
        for tag in ("failure", "error", "skipped"):
            el = tc.find(tag)
            if el is not None:
                outcome = {"failure": "failed", "error": "failed", "skipped": "skipped"}[tag]
                why = (el.get("message") or (el.text or "")).strip().splitlines()[0][:300] if (
                    el.get("message") or el.text
                ) else tag  # fmt: skip
                break
        out = tc.findtext("system-out") or ""
        reports = re.findall(r"^(.+?: Report\(.*\)|finetune episodes finished .*)$", out, flags=re.M)
        cases.append({
            "id": f"{module.replace('.', '/')}.py::{name}",
            "kind": kind_of(module),
            "doc": doc_line(module, name),
            "outcome": outcome,
            "why": why,
            "time_s": round(float(tc.get("time", 0.0)), 2),
            "harness": "; ".join(reports[-3:]) if reports else None,
        })  # fmt: skip
    return cases


def _md(report: dict[str, Any]) -> str:
    m = report["machine"]
    lines = [
        "# Reliability: fault injection (kill -9, disk, concurrency, malformed input)",
        "",
        f"{machine_line(m)}  ",
        f"Outcomes: {', '.join(f'{k} {v}' for k, v in report['totals'].items())}",
        "",
        "| run | command | commit | wall (s) | load average at the end |",
        "|---|---|---|---|---|",
    ]
    for i, run in enumerate(report["runs"]):
        lines.append(
            f"| {i} | `{run['command']}` | `{run['commit'][:10]}` | {run['wall_s']:.0f} | {run['load_average']} |"
        )
    lines.append("")
    for kind in [*KINDS.values(), "other"]:
        cases = [c for c in report["cases"] if c["kind"] == kind]
        if not cases:
            continue
        lines += [
            f"## {kind} ({len(cases)} cases)",
            "",
            "| case | what it checks | outcome | time (s) | run |",
            "|---|---|---|---|---|",
        ]
        for c in cases:
            outcome = c["outcome"] + (f": {c['why']}" if c["why"] else "")
            lines.append(
                f"| `{c['id'].split('::', 1)[1]}` | {c['doc']} | {outcome.replace('|', '/')} | {c['time_s']} | "
                f"{c.get('run', 0)} |"
            )
        runs = [c for c in cases if c["harness"]]
        if runs:
            lines += ["", "Kill harness reports (points are (progress events, delay s, outcome)):", ""]
            lines += [f"- `{c['id'].split('::', 1)[1]}`: {c['harness']}" for c in runs]
        lines.append("")
    if any(c["kind"] == "malformed input" for c in report["cases"]) is False:
        lines += [
            "(No malformed-input cases ran: tests/reliability/test_malformed_inputs.py is not in this checkout.)",
            "",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(REPO / "results"), help="folder of reliability.json / reliability.md")
    p.add_argument("--pytest-args", default="", help="extra pytest arguments, e.g. \"-k 'not twenty'\"")
    p.add_argument("--update", action="store_true",
                   help="keep the existing report's cases that this run does not select (each keeps its run)")  # fmt: skip
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        junit = Path(tmp) / "reliability.xml"
        cmd = [sys.executable, "-m", "pytest", "tests/reliability", "-m", "slow or not slow", f"--junitxml={junit}",
               "-o", "junit_logging=system-out", "-q", "-p", "no:cacheprovider", *shlex.split(args.pytest_args)]  # fmt: skip
        t0 = time.time()
        rc = subprocess.run(cmd, cwd=REPO).returncode
        wall = time.time() - t0
        if not junit.exists():
            print(f"pytest wrote no report (exit {rc})", file=sys.stderr)
            return 1
        cases = parse_junit(junit)
    m = machine_info()
    out = Path(args.out)
    run = {
        "command": "pytest " + " ".join(shlex.quote(a) for a in cmd[3:] if not a.startswith("--junitxml")),
        "pytest_exit": rc,
        "wall_s": round(wall, 1),
        "commit": m["git_commit"],
        "load_average": m["load_average"],
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    runs, kept = [run], []
    previous = out / "reliability.json"
    if args.update and previous.is_file():
        old = json.loads(previous.read_text())
        if "runs" not in old:  # a report of one run, written before reports kept their runs
            m_old = old.get("machine", {})
            old["runs"] = [{"command": old.get("command", ""), "pytest_exit": old.get("pytest_exit"),
                            "wall_s": old.get("wall_s", 0.0), "commit": m_old.get("git_commit", "unknown"),
                            "load_average": m_old.get("load_average"), "date": ""}]  # fmt: skip
        runs = [*old["runs"], run]
        fresh = {c["id"] for c in cases}
        kept = [c for c in old.get("cases", []) if c["id"] not in fresh]
    for c in cases:
        c["run"] = len(runs) - 1
    cases = kept + cases
    totals: dict[str, int] = {}
    for c in cases:
        totals[c["outcome"]] = totals.get(c["outcome"], 0) + 1
    report = {
        "runs": runs,
        "totals": totals,
        "machine": m,  # of the latest run (each run keeps its own commit and load average)
        "cases": sorted(cases, key=lambda c: c["id"]),
    }
    atomic_write_json(out / "reliability.json", report, indent=1)
    atomic_write_text(out / "reliability.md", _md(report))
    print(f"wrote {out / 'reliability.md'}: {totals}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
