"""Environment throughput: TorchRL env steps/s in one process, and collector frames/s with 2 workers.

    MUJOCO_GL=egl python benchmarks/env_speed.py --task sorting --image-size 64 --steps 200 --collector-frames 400

Two settings, side by side in one run: ``before`` = robosuite's meshes and robosuite's OSC
(``render_quality="full", fast_controller=False``, what every env was before both options existed) and
``default`` = ``render_quality="fast"`` with `viola_envs.fast_osc` (today's defaults). Cases (random actions,
episodes reset when done): (a) two cameras, (b) no cameras, (c) cameras + ground-truth boxes, in one process,
the settings alternating over ``--rounds``; (d) a ``MultiSyncCollector`` with 2 worker processes
(``OMP_NUM_THREADS=1``) and cameras, once per setting. Writes ``results/env_speed.json`` and ``.md``.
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
from viola_rl.hardware import machine_info, machine_line

logger = logging.getLogger("env_speed")


SETTINGS: dict[str, dict[str, Any]] = {
    "before": {"render_quality": "full", "fast_controller": False},
    "default": {"render_quality": "fast", "fast_controller": True},
}
CASES: dict[str, dict[str, Any]] = {
    "cameras": {"camera_obs": True},
    "no_cameras": {"camera_obs": False},
    "cameras_gt_boxes": {"camera_obs": True, "gt_boxes": True},
}


def _single(task: str, steps: int, image_size: int, rounds: int, **kwargs: Any) -> dict[str, dict[str, Any]]:
    """steps/s of each setting in one process; the settings alternate over ``rounds`` (same load for both)."""
    from viola_rl.envs import make_env

    envs, out = {}, {}
    for name, setting in SETTINGS.items():
        t0 = time.perf_counter()
        envs[name] = make_env(task, image_size=image_size, seed=0, **setting, **kwargs)
        envs[name].reset()
        out[name] = {"build_s": round(time.perf_counter() - t0, 2), "rounds_steps_per_s": []}
        envs[name].rollout(5, break_when_any_done=False)  # warm-up
    for r in range(rounds):
        for name in SETTINGS if r % 2 == 0 else list(SETTINGS)[::-1]:
            t0 = time.perf_counter()
            envs[name].rollout(steps, break_when_any_done=False, auto_reset=True)
            out[name]["rounds_steps_per_s"].append(round(steps / (time.perf_counter() - t0), 2))
    for name, env in envs.items():
        env.close()
        out[name]["steps_per_s"] = round(sum(out[name]["rounds_steps_per_s"]) / rounds, 2)
    out["ratio"] = round(out["default"]["steps_per_s"] / out["before"]["steps_per_s"], 2)
    return out


def _collector(task: str, frames: int, image_size: int, workers: int, **setting: Any) -> dict[str, float]:
    from torchrl.collectors import MultiSyncCollector

    from viola_rl.envs import make_env

    per_batch = 50 * workers
    fn = functools.partial(make_env, task, image_size=image_size, **setting)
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
        "# Environment throughput: robosuite's meshes and OSC (`before`) vs today's defaults",
        "",
        f"Task `{report['task']}`, {report['image_size']}x{report['image_size']} images, random actions. "
        f'Command: `{report["command"]}` at commit `{m.get("git_commit")}`. `before` = `render_quality="full", '
        'fast_controller=False`; `default` = `render_quality="fast"` + `viola_envs.fast_osc`.',
        "",
        "| case | before | default | ratio |",
        "|---|---|---|---|",
    ]
    labels = {
        "cameras": "(a) one process, two cameras",
        "no_cameras": "(b) one process, no cameras",
        "cameras_gt_boxes": "(c) one process, cameras + gt boxes",
    }
    for case, label in labels.items():
        row = r[case]
        lines.append(
            f"| {label} | {row['before']['steps_per_s']} steps/s | {row['default']['steps_per_s']} steps/s | "
            f"**{row['ratio']}x** |"
        )
    c = r["collector"]
    lines += [
        f"| (d) MultiSyncCollector, {c['before']['workers']} workers, cameras | {c['before']['frames_per_s']} "
        f"frames/s | {c['default']['frames_per_s']} frames/s | **{c['ratio']}x** |",
        "",
        f"{machine_line(m)}; {m['platform']}, "
        f"MUJOCO_GL={m['MUJOCO_GL']}; torchrl {m['torchrl']}, robosuite {m['robosuite']}, "
        f"mujoco {m['mujoco']}. Load average at the end: {', '.join(f'{x:.2f}' for x in m['load_average'])}.",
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
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds per single-process case")
    parser.add_argument("--out", default="results", help="directory for env_speed.json / env_speed.md")
    parser.add_argument(
        "--caveat", default="measured while other jobs shared the CPU; treat as lower bounds."
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    results: dict[str, Any] = {}
    for name, kwargs in CASES.items():
        results[name] = _single(args.task, args.steps, args.image_size, args.rounds, **kwargs)
        logger.info("%s: %s", name, results[name])
    results["collector"] = {
        name: _collector(args.task, args.collector_frames, args.image_size, args.workers, **setting)
        for name, setting in SETTINGS.items()
    }
    c = results["collector"]
    c["ratio"] = round(c["default"]["frames_per_s"] / c["before"]["frames_per_s"], 2)
    logger.info("collector: %s", c)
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
