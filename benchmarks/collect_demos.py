"""Wall time of collecting scripted-expert demonstrations (issue: 100 Sorting demos at 128 px, 2 workers).

    python benchmarks/collect_demos.py --task sorting --demos 100 --image-size 128 --workers 2

Writes results/collect_<task>.json and .md (atomically, with the machine). The dataset goes to outputs/
(git-ignored); a re-run resumes it, so delete it first for a timing from scratch (the script refuses to time a
resumed run).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

from viola_rl.atomic import atomic_write_json, atomic_write_text
from viola_rl.data.collect import collect_demos
from viola_rl.data.validation import validate
from viola_rl.hardware import machine_info, machine_line


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="sorting")
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--noise", type=float, default=0.05, help="expert action noise")
    p.add_argument("--data", default=None, help="dataset path (default: outputs/<task>_<size>px_<n>.hdf5)")
    p.add_argument("--out", default="results")
    args = p.parse_args(argv)
    data = Path(args.data or f"outputs/{args.task}_{args.image_size}px_{args.demos}.hdf5")
    if data.exists() or data.with_name(data.name + ".parts").exists():
        raise SystemExit(f"{data} (or its .parts folder) exists: delete it to time a collection from scratch")
    t0 = time.perf_counter()
    stats = collect_demos(args.task, args.demos, data, workers=args.workers, image_size=args.image_size,
                          noise=args.noise, seed=0)  # fmt: skip
    wall = time.perf_counter() - t0
    problems = validate(data, strict=False)
    result = {
        "command": "python benchmarks/collect_demos.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "task": args.task, "demos": args.demos, "image_size": args.image_size, "workers": args.workers,
        "noise": args.noise, "wall_s": round(wall, 1), "stats": dataclasses.asdict(stats),
        "expert_success_rate": stats.successes / max(stats.attempts, 1), "validation_problems": problems,
        "file_mb": round(data.stat().st_size / 2**20, 1), "machine": machine_info(),
        "load_average_end": os.getloadavg(),
    }  # fmt: skip
    out = Path(args.out)
    atomic_write_json(out / f"collect_{args.task}.json", result, indent=2)
    md = (
        f"# Demonstration collection: {args.task}\n\n"
        f"{args.demos} demos at {args.image_size} px, {args.workers} workers, expert noise {args.noise}.\n\n"
        f"| wall time | attempts | successes | failures | expert success | steps | file |\n|---|---|---|---|---|---|---|\n"
        f"| {wall / 60:.1f} min | {stats.attempts} | {stats.successes} | {stats.failures} | "
        f"{result['expert_success_rate']:.1%} | {stats.steps} | {result['file_mb']} MB |\n\n"
        f"Validation problems: {problems or 'none'}. Load average at the end: {os.getloadavg()[0]:.1f}.\n\n"
        f"{machine_line(result['machine'])}; commit `{result['machine']['git_commit']}`.\n\n"
        f"Command: `{result['command']}`\n"
    )
    atomic_write_text(out / f"collect_{args.task}.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
