"""Success rate and episode length of the scripted experts, per task and variant.

    OMP_NUM_THREADS=1 python benchmarks/expert_success.py --tasks kitchen --seeds 0-49 --noise 0.1

For every (task, variant) cell and every seed: ``viola_envs.make_task(task, variant, camera_obs=False)``,
``env.reset(seed=seed)``, ``viola_envs.experts.make_expert(env, noise=noise, seed=seed)``, then expert actions
until the episode ends (success, horizon, or simulation failure). An episode whose expert has finished (or
given up) without success is stopped ``--patience`` steps later and counted as a failure (it cannot succeed
any more). Runs in one process, no network. Writes ``results/expert_success.json`` and ``.md`` (atomically);
the JSON keeps every episode (seed, success, length, and for the kitchen the phase it stopped in).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from viola_rl.atomic import atomic_write_text
from viola_rl.hardware import machine_info, machine_line

logger = logging.getLogger("expert_success")

TASKS = ("sorting", "stacking", "kitchen")
VARIANTS = ("canonical", "placement", "distractor")
KITCHEN_PHASES = ("bread_in_pot", "pot_to_stove", "stove_on", "pot_to_serving", "stove_off", "finished")


def parse_seeds(text: str) -> list[int]:
    """``"0-49"`` -> [0, ..., 49]; ``"1,3,5-7"`` -> [1, 3, 5, 6, 7]."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = (int(v) for v in part.split("-", 1))
            if hi < lo:
                raise ValueError(f"bad seed range {part!r}: the end is below the start")
            seeds.extend(range(lo, hi + 1))
        else:
            seeds.append(int(part))
    if not seeds:
        raise ValueError(f"no seeds in {text!r}; use e.g. 0-49 or 1,3,5")
    return seeds


def run_episode(env, expert_factory, seed: int, patience: int) -> dict[str, Any]:
    """One expert episode; returns seed, success, length and (kitchen) the phase it stopped in."""
    obs = env.reset(seed=seed)
    expert = expert_factory(env, seed)
    done_at: int | None = None
    success = sim_failure = False
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        steps += 1
        if terminated or truncated:
            success, sim_failure = bool(terminated), bool(info.get("sim_failure", False))
            break
        if getattr(expert, "done", False):
            done_at = steps if done_at is None else done_at
            if steps - done_at >= patience:
                break
    record: dict[str, Any] = {"seed": seed, "success": success, "length": steps}
    if sim_failure:
        record["sim_failure"] = True
    if hasattr(expert, "phase"):
        stopped = getattr(expert, "gave_up", None)
        record["phase"] = KITCHEN_PHASES[min(expert.phase if stopped is None else stopped, 5)]
        record["gave_up"] = stopped is not None
    return record


def run_cell(task: str, variant: str, seeds: list[int], noise: float, patience: int) -> dict[str, Any]:
    import viola_envs
    from viola_envs.experts import make_expert

    env = viola_envs.make_task(task, variant, camera_obs=False)
    t0 = time.perf_counter()
    episodes = []
    try:
        for seed in seeds:
            ep = run_episode(env, lambda e, s: make_expert(e, noise=noise, seed=s), seed, patience)
            episodes.append(ep)
            logger.info("%s/%s seed %d: %s", task, variant, seed, ep)
    finally:
        env.close()
    ok = [e for e in episodes if e["success"]]
    failures = [e for e in episodes if not e["success"]]
    return {
        "task": task,
        "variant": variant,
        "horizon": int(env.horizon),
        "episodes": len(episodes),
        "successes": len(ok),
        "success_rate": len(ok) / len(episodes),
        "mean_length_success": float(np.mean([e["length"] for e in ok])) if ok else None,
        "mean_length_all": float(np.mean([e["length"] for e in episodes])),
        "failed_seeds": [e["seed"] for e in failures],
        "failure_phases": [e.get("phase") for e in failures],
        "seconds": round(time.perf_counter() - t0, 1),
        "per_episode": episodes,
    }


def _merge(old: list[dict[str, Any]], cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The new cells plus the old report's cells of other (task, variant) pairs, in a fixed order."""
    new_keys = {(c["task"], c["variant"]) for c in cells}
    merged = [c for c in old if (c["task"], c["variant"]) not in new_keys] + cells
    order = {(t, v): i for i, (t, v) in enumerate((t, v) for t in TASKS for v in VARIANTS)}
    return sorted(merged, key=lambda c: order.get((c["task"], c["variant"]), len(order)))


def _markdown(report: dict[str, Any]) -> str:
    m = report["machine"]
    lines = [
        "# Scripted expert success",
        "",
        "Scripted experts (`viola_envs.experts.make_expert`) on `viola_envs.make_task(task, variant, "
        "camera_obs=False)`, Gaussian noise of std `noise` on the xyz action, one episode per seed.",
        "",
        "| task | variant | noise | seeds | success | mean length (successes) | mean length (all) "
        "| failed seeds (phase) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in report["cells"]:
        length = f"{c['mean_length_success']:.1f}" if c["mean_length_success"] is not None else "-"
        failed = ", ".join(
            f"{s} ({p})" if p else str(s) for s, p in zip(c["failed_seeds"], c["failure_phases"], strict=True)
        )
        lines.append(
            f"| {c['task']} | {c['variant']} | {c['noise']} | {c['seeds']} | {c['successes']}/{c['episodes']} ({100 * c['success_rate']:.0f} %) "
            f"| {length} | {c['mean_length_all']:.1f} | {failed or '-'} |"
        )
    commands = sorted({c["command"] for c in report["cells"]})
    lines += [
        "",
        "A failed episode is stopped once its expert has finished or given up (plus `patience` steps, 40 by "
        "default), so 'mean length (all)' is not a horizon-length average. Kitchen failure phases name the "
        "sub-goal the expert was working on (or gave up on) when it stopped.",
        "",
        "Commands (run from the repository root):",
        "",
        *[f"- `{cmd}`" for cmd in commands],
        "",
        f"{machine_line(m)}; robosuite {m['robosuite']}, mujoco {m['mujoco']}. Wall time per cell (s): "
        + ", ".join(f"{c['task']}/{c['variant']} {c['seconds']:.0f}" for c in report["cells"])
        + ".",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--seeds", default="0-49", help="e.g. 0-49 or 1,3,5-7 (default 0-49)")
    parser.add_argument("--noise", type=float, default=0.1, help="std of the action noise (default 0.1)")
    parser.add_argument("--patience", type=int, default=40, help="steps after the expert is done")
    parser.add_argument("--out", type=Path, default=Path("results/expert_success"), help="output stem")
    parser.add_argument(
        "--fresh",
        action="store_true",
        help="drop the cells of an existing report (default: keep the other cells)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    for name in ("robosuite", "robosuite_logs", "OpenGL"):
        logging.getLogger(name).setLevel(logging.WARNING)
    seeds = parse_seeds(args.seeds)
    machine = machine_info()
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])])
    json_path = args.out.with_suffix(".json")
    old = [] if args.fresh or not json_path.exists() else json.loads(json_path.read_text()).get("cells", [])
    cells: list[dict[str, Any]] = []
    for task in args.tasks:
        for variant in args.variants:
            cell = run_cell(task, variant, seeds, args.noise, args.patience)
            cell.update(noise=args.noise, seeds=args.seeds, patience=args.patience, command=command)
            cells.append(cell)
            logger.info("%s/%s: %d/%d", task, variant, cell["successes"], cell["episodes"])
            # written after every cell, so an interrupted run keeps the cells it finished
            report = {"machine": machine, "cells": _merge(old, cells)}
            atomic_write_text(json_path, json.dumps(report, indent=2) + "\n")
            atomic_write_text(args.out.with_suffix(".md"), _markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
