"""Demo collection time with robosuite's meshes and OSC (``before``) vs today's defaults, in one run.

    python benchmarks/collect_speed.py --task sorting --demos 20 --image-size 64 --workers 2

Each setting collects ``--demos`` scripted-expert demonstrations (noise 0.05, the example's) from scratch into
a temporary folder with ``--workers`` processes, rendering only the kept frames; ``before`` =
``render_quality="full", fast_controller=False``, ``default`` = ``render_quality="fast"`` with
`viola_envs.fast_osc`. The same seeds give the same episodes in both (physics is unchanged), so the two
collections do the same work. Writes ``results/collect_speed_<task>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import shlex
import sys
import tempfile
from pathlib import Path
from typing import Any

import viola_envs
from viola_rl.atomic import atomic_write_json, atomic_write_text
from viola_rl.data.collect import collect_demos
from viola_rl.hardware import machine_info, machine_line

SETTINGS: dict[str, dict[str, Any]] = {
    "before": {"render_quality": "full", "fast_controller": False},
    "default": {"render_quality": "fast", "fast_controller": True},
}


def collect(task: str, demos: int, image_size: int, workers: int, setting: dict[str, Any]) -> dict[str, Any]:
    factory = functools.partial(viola_envs.make_task, fast_controller=setting["fast_controller"])
    with tempfile.TemporaryDirectory() as tmp:
        stats = collect_demos(
            task, demos, Path(tmp) / "demos.hdf5", image_size=image_size, workers=workers, noise=0.05,
            env_factory=factory, render_quality=setting["render_quality"],
        )  # fmt: skip
    return dataclasses.asdict(stats)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="sorting", help="default: sorting")
    p.add_argument("--demos", type=int, default=20, help="demonstrations per setting (default: 20)")
    p.add_argument("--image-size", type=int, default=64, help="default: 64")
    p.add_argument("--workers", type=int, default=2, help="default: 2")
    p.add_argument("--out", default="results", help="default: results")
    p.add_argument("--caveat", default="", help="a note on the machine's load, written into the table")
    args = p.parse_args(argv)
    rows = {
        name: collect(args.task, args.demos, args.image_size, args.workers, s) for name, s in SETTINGS.items()
    }
    ratio = rows["before"]["elapsed_s"] / rows["default"]["elapsed_s"]
    m = machine_info()
    command = "python benchmarks/collect_speed.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    report = {"task": args.task, "command": command, "results": rows, "ratio": ratio, "machine": m,
              "caveat": args.caveat}  # fmt: skip
    lines = [
        f"# Collecting {args.demos} {args.task} demos at {args.image_size} px, {args.workers} workers",
        "",
        f"Command: `{command}` at commit `{m.get('git_commit')}`; {machine_line(m)}.",
        "",
        "| setting | wall time | of which render (s, all workers) | sim (s, all workers) |",
        "|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['elapsed_s'] / 60:.2f} min | {r['render_s']:.0f} | {r['sim_s']:.0f} |")
    lines += ["", f"Speed-up: **{ratio:.2f}x**. {args.caveat}", ""]
    atomic_write_json(Path(args.out) / f"collect_speed_{args.task}.json", report, indent=1)
    atomic_write_text(Path(args.out) / f"collect_speed_{args.task}.md", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
