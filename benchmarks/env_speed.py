"""Environment throughput: TorchRL env steps/s in one process, and collector frames/s with 2 workers.

    MUJOCO_GL=egl python benchmarks/env_speed.py --task sorting --steps 200 --collector-frames 400

Cases (random actions, episodes reset when done): (a) two 128x128 cameras, (b) no cameras,
(c) cameras + ground-truth boxes, (d) a ``MultiSyncCollector`` with 2 worker processes
(``OMP_NUM_THREADS=1``) and cameras. Writes ``results/env_speed.json`` and ``results/env_speed.md``.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from viola_rl.atomic import atomic_write_text
from viola_rl.hardware import machine_info

logger = logging.getLogger("env_speed")


def _single(task: str, steps: int, image_size: int, **kwargs: Any) -> dict[str, float]:
    from viola_rl.envs import make_env

    t0 = time.perf_counter()
    env = make_env(task, image_size=image_size, seed=0, **kwargs)
    env.reset()
    build_s = time.perf_counter() - t0
    env.rollout(5, break_when_any_done=False)  # warm-up
    t0 = time.perf_counter()
    env.rollout(steps, break_when_any_done=False, auto_reset=True)
    elapsed = time.perf_counter() - t0
    env.close()
    return {
        "steps": steps,
        "seconds": round(elapsed, 3),
        "steps_per_s": round(steps / elapsed, 2),
        "build_s": round(build_s, 2),
    }


def _collector(task: str, frames: int, image_size: int, workers: int) -> dict[str, float]:
    from torchrl.collectors import MultiSyncCollector

    from viola_rl.envs import make_env

    per_batch = 50 * workers
    fn = functools.partial(make_env, task, image_size=image_size)
    t0 = time.perf_counter()
    collector = MultiSyncCollector(
        [fn] * workers,
        policy=None,
        frames_per_batch=per_batch,
        total_frames=frames + per_batch,
        num_sub_threads=1,
    )
    it = iter(collector)
    next(it)  # start-up and first batch are not timed
    startup = time.perf_counter() - t0
    collected, t0 = 0, time.perf_counter()
    for batch in it:
        collected += batch.numel()
    elapsed = time.perf_counter() - t0
    collector.shutdown()
    return {
        "workers": workers,
        "frames": collected,
        "seconds": round(elapsed, 3),
        "frames_per_s": round(collected / elapsed, 2),
        "startup_s": round(startup, 2),
    }


def _machine() -> dict[str, Any]:
    """:func:`viola_rl.hardware.machine_info` plus the rendering backend."""
    return {**machine_info(), "MUJOCO_GL": os.environ.get("MUJOCO_GL")}


def _markdown(report: dict[str, Any]) -> str:
    r, m = report["results"], report["machine"]
    lines = [
        "# Environment throughput",
        "",
        f"Task `{report['task']}`, {report['image_size']}x{report['image_size']} images, random actions. "
        f"Command: `{report['command']}`",
        "",
        "| case | rate |",
        "|---|---|",
        f"| (a) one process, two cameras | {r['cameras']['steps_per_s']} steps/s |",
        f"| (b) one process, no cameras | {r['no_cameras']['steps_per_s']} steps/s |",
        f"| (c) one process, cameras + gt boxes | {r['cameras_gt_boxes']['steps_per_s']} steps/s |",
        f"| (d) MultiSyncCollector, {r['collector']['workers']} workers, cameras | "
        f"{r['collector']['frames_per_s']} frames/s (start-up {r['collector']['startup_s']} s) |",
        "",
        f"Machine: {m['cpu']} ({m['cpu_count']} cores), {m['platform']}, MUJOCO_GL={m['MUJOCO_GL']}; "
        f"torch {m['torch']}, torchrl {m['torchrl']}, robosuite {m['robosuite']}, mujoco {m['mujoco']}. "
        f"Load average at the end: {', '.join(f'{x:.2f}' for x in m['load_average'])}.",
        "",
        f"Caveat: {report['caveat']}",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="sorting")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=200, help="timed steps per single-process case")
    parser.add_argument(
        "--collector-frames", type=int, default=400, help="timed frames of the collector case"
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="results", help="directory for env_speed.json / env_speed.md")
    parser.add_argument(
        "--caveat", default="measured while other jobs shared the CPU; treat as lower bounds."
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    results = {}
    for name, kwargs in (
        ("cameras", {"camera_obs": True}),
        ("no_cameras", {"camera_obs": False}),
        ("cameras_gt_boxes", {"camera_obs": True, "gt_boxes": True}),
    ):
        results[name] = _single(args.task, args.steps, args.image_size, **kwargs)
        logger.info("%s: %s", name, results[name])
    results["collector"] = _collector(args.task, args.collector_frames, args.image_size, args.workers)
    logger.info("collector: %s", results["collector"])
    report = {
        "task": args.task,
        "image_size": args.image_size,
        "command": "MUJOCO_GL=egl python benchmarks/env_speed.py "
        + shlex.join(argv if argv is not None else sys.argv[1:]),
        "results": results,
        "machine": _machine(),
        "caveat": args.caveat,
    }
    out = Path(args.out)
    for name, text in (
        ("env_speed.json", json.dumps(report, indent=2) + "\n"),
        ("env_speed.md", _markdown(report)),
    ):
        atomic_write_text(out / name, text)
    logger.info("wrote %s and %s", out / "env_speed.json", out / "env_speed.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
