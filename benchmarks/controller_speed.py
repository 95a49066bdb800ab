"""Physics-only control step speed with robosuite's OSC and with `viola_envs.fast_osc`, side by side.

    python benchmarks/controller_speed.py --task sorting --rounds 3 --steps 200

For each controller (OSC_POSITION, OSC_POSE) two envs are built with ``camera_obs=False`` (robosuite's
controllers and the fast ones), reset with the same seed and driven by the same random actions; their timed
rounds alternate in one process (robosuite, fast, robosuite, fast, ...) so that both see the same machine
load. Reported: `TaskEnv.step` rates of both, their ratio, the share of a step spent in the env's
``_pre_action`` (the robot / controller code run at every physics substep) and whether the two envs still
have bitwise identical MuJoCo states at the end. Writes ``results/controller_speed.json`` and
``results/controller_speed.md``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import os
import shlex
import statistics
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

import viola_envs  # noqa: E402
from viola_envs.fast_osc import fast_osc_enabled  # noqa: E402
from viola_rl.atomic import atomic_write_text  # noqa: E402
from viola_rl.hardware import machine_info, machine_line  # noqa: E402

logger = logging.getLogger("controller_speed")

REPO = Path(__file__).resolve().parents[1]


class _Timed:
    """Wraps an env's ``_pre_action`` (whatever it is) and accumulates the time spent in it."""

    def __init__(self, robosuite_env: Any):
        self.inner = robosuite_env._pre_action
        self.seconds = 0.0
        robosuite_env._pre_action = self

    def __call__(self, action: Any, policy_step: bool = False) -> None:
        t0 = time.perf_counter()
        self.inner(action, policy_step)
        self.seconds += time.perf_counter() - t0


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _run_round(env: Any, timer: _Timed, actions: np.ndarray, seed: int) -> dict[str, float]:
    """``len(actions)`` env steps (resetting with ``seed`` when an episode ends); seconds and controller share."""
    timer.seconds = 0.0
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset(seed=seed)
    elapsed = time.perf_counter() - t0
    return {"seconds": elapsed, "pre_action_seconds": timer.seconds}


def _bench(task: str, controller: str, rounds: int, steps: int, seed: int) -> dict[str, Any]:
    envs = {}
    for name in ("robosuite", "fast"):
        env = viola_envs.make_task(
            task, camera_obs=False, controller=controller, fast_controller=name == "fast"
        )
        if name == "fast" and not fast_osc_enabled(env.env):
            raise RuntimeError(f"fast OSC not applicable to {task}/{controller}")
        env.reset(seed=seed)
        envs[name] = (env, _Timed(env.env))
    rng = np.random.default_rng(seed)
    dim = envs["fast"][0].action_dim
    warmup = rng.uniform(-1, 1, (10, dim))
    for env, _ in envs.values():
        for a in warmup:
            env.step(a)
    rows: dict[str, list[dict[str, float]]] = {"robosuite": [], "fast": []}
    for r in range(rounds):
        actions = rng.uniform(-1, 1, (steps, dim))
        for name in ("robosuite", "fast") if r % 2 == 0 else ("fast", "robosuite"):
            env, timer = envs[name]
            rows[name].append(_run_round(env, timer, actions, seed))
            logger.info(
                "%s %s round %d: %.1f steps/s", controller, name, r, steps / rows[name][-1]["seconds"]
            )
    identical = bool(np.array_equal(envs["robosuite"][0].get_state(), envs["fast"][0].get_state()))
    out: dict[str, Any] = {"controller": controller, "fast_enabled": fast_osc_enabled(envs["fast"][0].env)}
    for name, rs in rows.items():
        rates = [steps / x["seconds"] for x in rs]
        share = sum(x["pre_action_seconds"] for x in rs) / sum(x["seconds"] for x in rs)
        out[name] = {
            "steps_per_s": round(statistics.median(rates), 2),
            "steps_per_s_rounds": [round(x, 2) for x in rates],
            "ms_per_step": round(1e3 / statistics.median(rates), 3),
            "controller_share": round(share, 3),
            "controller_ms_per_step": round(
                1e3 * sum(x["pre_action_seconds"] for x in rs) / (steps * len(rs)), 3
            ),
        }
    out["speedup"] = round(out["fast"]["steps_per_s"] / out["robosuite"]["steps_per_s"], 3)
    out["states_identical_at_end"] = identical
    return out


def _markdown(report: dict[str, Any]) -> str:
    m = report["machine"]
    lines = [
        "# Controller speed: robosuite OSC vs viola_envs.fast_osc",
        "",
        f"Task `{report['task']}`, `camera_obs=False`, random actions, {report['rounds']} alternating rounds of "
        f"{report['steps']} `TaskEnv.step` calls per env (median round reported). "
        f"Command: `{report['command']}`",
        "",
        "| controller | robosuite steps/s | fast steps/s | speed-up | controller share (robosuite / fast) "
        "| controller ms/step (robosuite / fast) | identical states |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in report["results"]:
        rs, fa = r["robosuite"], r["fast"]
        lines.append(
            f"| {r['controller']} | {rs['steps_per_s']} | {fa['steps_per_s']} | {r['speedup']}x "
            f"| {rs['controller_share']:.0%} / {fa['controller_share']:.0%} "
            f"| {rs['controller_ms_per_step']} / {fa['controller_ms_per_step']} | {r['states_identical_at_end']} |"
        )
    lines += [
        "",
        "Controller share: time in the env's `_pre_action` (robot control and part controllers, run at every "
        "physics substep) over the step time.",
        "",
        f"{machine_line(m)}; load average at the end "
        f"{', '.join(f'{x:.2f}' for x in m['load_average'] or [])}; robosuite {m['robosuite']}, "
        f"mujoco {m['mujoco']}, numpy {m['numpy']}, numba {m['numba']}. Git commit `{m['git_commit']}`"
        f"{' (uncommitted changes present)' if m['git_dirty'] else ''}.",
        "",
        f"CPU flags: `{m['cpu_flags_all']}`",
        "",
    ]
    if report.get("caveat"):
        lines += [f"Caveat: {report['caveat']}", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="sorting")
    parser.add_argument("--controllers", default="OSC_POSITION,OSC_POSE", help="comma-separated")
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds per env (alternating)")
    parser.add_argument("--steps", type=int, default=200, help="env steps per round")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results", help="directory for controller_speed.json / .md")
    parser.add_argument("--caveat", default="", help="free-text note recorded with the results")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    results = [
        _bench(args.task, c.strip(), args.rounds, args.steps, args.seed)
        for c in args.controllers.split(",")
        if c.strip()
    ]
    for r in results:
        logger.info(
            "%s: robosuite %.1f steps/s, fast %.1f steps/s, speed-up %.2fx, controller share %.0f%% -> %.0f%%, "
            "identical states: %s",
            r["controller"],
            r["robosuite"]["steps_per_s"],
            r["fast"]["steps_per_s"],
            r["speedup"],
            100 * r["robosuite"]["controller_share"],
            100 * r["fast"]["controller_share"],
            r["states_identical_at_end"],
        )
    # the physics runs no torch: the precision recorded is only what "auto" would pick here
    machine = {
        **machine_info(),
        "numba": _version("numba"),  # robosuite's OSC math is numba-compiled where numba is installed
    }
    report = {
        "task": args.task,
        "rounds": args.rounds,
        "steps": args.steps,
        "seed": args.seed,
        "command": "python benchmarks/controller_speed.py "
        + shlex.join(argv if argv is not None else sys.argv[1:]),
        "results": results,
        "machine": machine,
        "caveat": args.caveat,
    }
    out = Path(args.out)
    atomic_write_text(out / "controller_speed.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(out / "controller_speed.md", _markdown(report))
    logger.info("wrote %s and %s", out / "controller_speed.json", out / "controller_speed.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
