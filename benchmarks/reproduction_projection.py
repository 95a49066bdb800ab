"""Projected wall time of the full three-task reproduction on N machines, from measured per-machine rates.

    python benchmarks/reproduction_projection.py                       # rates from results/*.json
    python benchmarks/reproduction_projection.py --steps 100000 --machines 1 8 32 128

Writes ``results/reproduction_projection.{json,md}``. The workload is the results protocol of
``docs/evaluation.md`` on every task: 3 tasks x 4 methods x ``--seeds`` training seeds, plus the tuning runs
(one per learning rate of the grid, seed 0 reused as a reported seed) and the paper's 5 ablations (1 seed);
every reported cell is ``--scenes`` test scenes of up to the task's horizon (1000 Canonical, 1200 the other
three variants), on 4 variants for the methods and 2 (Canonical, Placement) for the ablations.

The formula (every quantity is in the JSON next to the result):

    T(N) = T_train(N) + T_eval(N)
    T_train(N) = ceil(P / N) * S * t_step                    (P independent runs dealt to N machines;
                                                             N >= P: S * t_step / (k * e))
    T_eval(N)  = E * H_mean / (N * r_eval * (1 - o))           (episodes dealt to N machines by Ray)

with P training runs of S steps at t_step seconds per step on one machine, E episodes of H_mean env steps on
average (the horizon, an upper bound: successes end sooner), r_eval env steps per second per machine with the
policy acting (the local evaluator's rate), and o the Ray driver's share of an episode's time. Training
parallelises over runs first: with more machines than runs, DDP (``torchrun``) splits one run over k machines,
at ``t_step / (k * e)`` per step with e the per-rank efficiency. t_step (one run alone on a machine, all its
cores) and e (two 1-thread ranks against one) come from ``results/distributed_train.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from viola_rl.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from viola_rl.hardware import machine_info, machine_line  # noqa: E402

TASKS, METHODS, VARIANTS = 3, 4, 4
ABLATIONS, ABLATION_VARIANTS = 5, 2
HORIZONS = {"canonical": 1000, "placement": 1200, "distractor": 1200, "camera_jitter": 1200}


def _json(name: str) -> dict:
    path = REPO / "results" / name
    return json.loads(path.read_text()) if path.is_file() else {}


def measured_rates() -> dict[str, Any]:
    """Per-machine rates from the committed results files (each with where it came from, and the machine of
    the training rates: ``machine`` of results/distributed_train.json)."""
    viola = _json("eval_throughput.json").get("cases", {}).get("viola")
    if viola is None:
        raise SystemExit(
            "results/eval_throughput.json has no 'viola' case: run benchmarks/eval_throughput.py"
        )
    r_eval = float(viola["steps_per_s"])
    runs = {
        (r["ranks"], r["threads_per_rank"]): r["median_step_s"]
        for r in _json("distributed_train.json").get("runs", [])
    }
    if not {(1, 1), (2, 1)} <= runs.keys():
        raise SystemExit(
            "results/distributed_train.json lacks its 1- and 2-rank runs: run benchmarks/distributed_train.py"
        )
    alone = min(t for (ranks, _), t in runs.items() if ranks == 1)
    efficiency = runs[(1, 1)] / (2 * runs[(2, 1)])
    dist = _json("distributed.json").get("cases", {})
    ray2 = dist.get("ray_2", {})
    overhead = float(ray2["overhead_ms_per_episode"]) / float(ray2["actor_ms_per_episode"]) if ray2 else 0.0
    return {
        "machine": _json("distributed_train.json").get("machine", {}),
        "t_step": alone,
        "t_step_source": "results/distributed_train.md: cpu preset, 1 rank x all threads, median s/step",
        "ddp_efficiency": efficiency,
        "ddp_efficiency_source": "results/distributed_train.md: t(1 rank x 1 thread) / (2 t(2 ranks x 1 thread))",
        "r_eval": r_eval,
        "r_eval_source": "results/eval_throughput.md: VIOLA (cpu size), evaluate_parallel's defaults, 2 workers",
        "ray_overhead": overhead,
        "ray_overhead_source": "results/distributed.md: Ray driver overhead / actor time per episode, 2 actors",
    }


def project(args: argparse.Namespace, rates: dict) -> dict:
    seeds = args.seeds
    runs = TASKS * (METHODS * seeds + METHODS * (args.lrs - 1) + ABLATIONS)
    h_methods = sum(HORIZONS.values()) / len(HORIZONS)
    h_ablations = (HORIZONS["canonical"] + HORIZONS["placement"]) / 2
    episodes_m = TASKS * METHODS * seeds * VARIANTS * args.scenes
    episodes_a = TASKS * ABLATIONS * ABLATION_VARIANTS * args.scenes
    env_steps = episodes_m * h_methods + episodes_a * h_ablations
    t_step, r_eval, o = float(rates["t_step"]), float(rates["r_eval"]), float(rates["ray_overhead"])
    rows = []
    for n in args.machines:
        if n >= runs:  # every run on its own machines: DDP over k = n // runs machines per run
            k = n // runs
            train = args.steps * t_step / (k * (float(rates["ddp_efficiency"]) if k > 1 else 1.0))
        else:
            k = 1
            train = math.ceil(runs / n) * args.steps * t_step
        evaluate = env_steps / (n * r_eval * (1 - o))
        rows.append(dict(machines=n, ddp_machines_per_run=k, train_h=train / 3600, eval_h=evaluate / 3600,
                         total_h=(train + evaluate) / 3600))  # fmt: skip
    return dict(
        workload=dict(
            training_runs=runs,
            steps_per_run=args.steps,
            seeds=seeds,
            lr_grid=args.lrs,
            episodes=episodes_m + episodes_a,
            env_steps_upper_bound=env_steps,
            scenes_per_cell=args.scenes,
        ),  # fmt: skip
        rates=rates,
        rows=rows,
    )


def markdown(out: dict) -> str:
    w, r = out["workload"], out["rates"]
    lines = [
        "# Projected time of the full three-task reproduction on N machines",
        "",
        f"`python benchmarks/reproduction_projection.py --steps {w['steps_per_run']}` "
        f"(commit `{out['commit']}`).",
        "",
        f"Workload: {w['training_runs']} training runs of {w['steps_per_run']} steps (3 tasks x 4 methods x "
        f"{w['seeds']} seeds, the tuning runs of a {w['lr_grid']}-point learning-rate grid, 5 ablations); "
        f"{w['episodes']} evaluation episodes ({w['scenes_per_cell']} test scenes per cell), at most "
        f"{w['env_steps_upper_bound']:.3g} env steps (every episode to its horizon).",
        "",
        f"Per-machine rates (one machine of this kind: {machine_line(r['machine'])}):",
        f"- t_step = {r['t_step']:.3f} s per training step, one run per machine ({r['t_step_source']})",
        f"- r_eval = {r['r_eval']:.1f} env steps/s with the policy acting ({r['r_eval_source']})",
        f"- o = {r['ray_overhead']:.4f} of an episode's time in the Ray driver ({r['ray_overhead_source']})",
        f"- DDP efficiency per rank e = {r['ddp_efficiency']:.2f} ({r['ddp_efficiency_source']}; used where "
        "machines outnumber runs)",
        "",
        "T(N) = ceil(P / N) * S * t_step + E * H_mean / (N * r_eval * (1 - o)) (module docstring).",
        "",
        "| machines | DDP machines per run | training (h) | evaluation (h) | total (h) | total (days) |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for row in out["rows"]:
        lines.append(
            f"| {row['machines']} | {row['ddp_machines_per_run']} | {row['train_h']:.1f} | {row['eval_h']:.1f} | "
            f"{row['total_h']:.1f} | {row['total_h'] / 24:.1f} |"
        )
    lines += [
        "",
        "The rates are measured on this project's 2-core CPU machines: a GPU machine trains the `paper` preset "
        "far faster (`benchmarks/gpu_check.sh` measures it) and changes t_step, not the formula. The evaluation "
        "term is an upper bound (episodes that succeed end before the horizon).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=4000, help="training steps per run (paper size: ~100k)")
    p.add_argument("--seeds", type=int, default=3, help="training seeds per reported cell")
    p.add_argument("--lrs", type=int, default=2, help="learning rates in each method's tuning grid")
    p.add_argument("--scenes", type=int, default=100, help="test scenes per cell (2 runs x 50)")
    p.add_argument("--machines", type=int, nargs="+", default=[1, 4, 16, 64, 256])
    p.add_argument("--out", default=str(REPO / "results"))
    args = p.parse_args(argv)
    out = project(args, measured_rates())
    out["machine"] = machine_info()  # where the projection was computed; the rates' machine is rates.machine
    out["commit"] = out["machine"]["git_commit"] or "unknown"
    folder = Path(args.out)
    atomic_write_json(folder / "reproduction_projection.json", out, indent=2)
    atomic_write_text(folder / "reproduction_projection.md", markdown(out))
    print(markdown(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
