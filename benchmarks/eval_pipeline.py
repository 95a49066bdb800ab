"""Evaluation throughput, lock step against the pipelined loop, side by side in one run.

Lock step (``run_episodes(pipeline=False)``, the default): all workers step, then wait while the policy acts
for all of them. Pipelined (``pipeline=True``): two batched envs, each stepping in a thread
while the policy acts for the other (:mod:`viola_rl.evaluation.engine`). Cases: env only (random actions) and
VIOLA (the ``cpu`` preset's sizes, random weights, the shipped sim RPN on upsampled frames) with 2 and 4
workers, in lock step (as ``evaluate_parallel`` runs by default, and with 1 inference thread) and pipelined. The rounds
alternate their order.

    python benchmarks/eval_pipeline.py --episodes 8 --horizon 100 --repeats 2 --out results/eval_pipeline

Writes ``<out>.json`` and ``<out>.md``; the ratio is the pipelined VIOLA's env steps/s over env only's with
the same workers (issue target: >= 0.8).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_throughput import _case  # noqa: E402  (the same timed case as benchmarks/eval_throughput.py)

from viola_rl.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from viola_rl.hardware import load_average, machine_info, machine_line  # noqa: E402

log = logging.getLogger("eval_pipeline")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="sorting")
    p.add_argument("--variant", default="canonical")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--out", default="results/eval_pipeline")
    p.add_argument("--note", default="")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from viola_rl.agents.viola import VIOLA
    from viola_rl.evaluation.engine import RandomPolicy

    agent = VIOLA(args.task, None, args.preset, logger=None)
    agent.get_proposal_module()
    size = agent.policy_config.image_size
    rand = RandomPolicy(agent.policy_config.action_dim)
    cases = {  # name: (policy, workers, label, extra _case kwargs)
        "env_only_2": (rand, 2, "env only, 2 workers", {}),
        "env_only_4": (rand, 4, "env only, 4 workers", {}),
        "viola_2": (agent, 2, "VIOLA, 2 workers, lock step (evaluate_parallel's defaults)", {}),
        "viola_2_1thread": (agent, 2, "VIOLA, 2 workers, lock step, 1 inference thread", {"threads": 1}),
        "viola_4_lock": (agent, 4, "VIOLA, 4 workers, lock step", {}),
        "viola_4_pipelined": (agent, 4, "VIOLA, 4 workers, pipelined (1 inference thread)", {"pipeline": True}),
    }  # fmt: skip
    load0 = load_average()
    threads0 = torch.get_num_threads()
    rounds: dict[str, list[dict]] = {n: [] for n in cases}
    for r in range(args.repeats):
        for name in list(cases) if r % 2 == 0 else list(cases)[::-1]:
            policy, workers, _, kw = cases[name]
            torch.set_num_threads(threads0)
            rounds[name].append(
                _case(policy, args.task, args.variant, workers, args.episodes, args.horizon, size, **kw)
            )
            log.info("round %d %s: %.2f env steps/s", r, name, rounds[name][-1]["steps_per_s"])
    measured = {}
    for name, runs in rounds.items():
        steps, secs = sum(x["env_steps"] for x in runs), sum(x["seconds"] for x in runs)
        measured[name] = {
            "workers": cases[name][1], "env_steps": steps, "seconds": round(secs, 3),
            "steps_per_s": round(steps / secs, 3), "pipelined": runs[0]["pipelined"],
            "inference_threads": runs[0]["inference_threads"],
            "policy_ms_per_call": round(sum(x["policy_ms_per_batched_step"] for x in runs) / len(runs), 3),
        }  # fmt: skip
    rate = {n: c["steps_per_s"] for n, c in measured.items()}
    summary = {
        "ratio_pipelined_4": round(rate["viola_4_pipelined"] / rate["env_only_4"], 3),
        "ratio_lock_2": round(rate["viola_2"] / rate["env_only_2"], 3),
        "pipelined_4_vs_lock_2": round(rate["viola_4_pipelined"] / rate["viola_2"], 3),
        "pipelined_4_vs_best_lock": round(
            rate["viola_4_pipelined"] / max(rate["viola_2"], rate["viola_2_1thread"], rate["viola_4_lock"]), 3
        ),
    }
    machine = machine_info()
    result = {"args": vars(args), "cases": measured, "labels": {n: c[2] for n, c in cases.items()},
              "summary": summary, "target_ratio": 0.8, "machine": machine, "load_average_start": load0}  # fmt: skip
    out = Path(args.out)
    atomic_write_json(out.with_suffix(".json"), result, indent=2)
    cmd = " ".join(["python benchmarks/eval_pipeline.py", *(sys.argv[1:] if argv is None else argv)])
    md = [
        f"# Evaluation throughput: lock step vs the pipelined loop ({args.task}/{args.variant}, {size} px)",
        "",
        "| case | loop | env steps | seconds | env steps/s | policy ms / call | inference threads |",
        "|---|---|---:|---:|---:|---:|---:|",
        *[f"| {cases[n][2]} | {'pipelined' if c['pipelined'] else 'lock step'} | {c['env_steps']} | {c['seconds']} "
          f"| {c['steps_per_s']} | {c['policy_ms_per_call'] if cases[n][0] is agent else '-'} "
          f"| {c['inference_threads']} |"
          for n, c in measured.items()],
        "",
        f"- VIOLA pipelined with 4 workers / env only with 4 workers: **{summary['ratio_pipelined_4']:.2f}** "
        f"(target >= 0.80: {'met' if summary['ratio_pipelined_4'] >= 0.8 else 'NOT met'}).",
        f"- Lock step with 2 workers / env only with 2 workers: {summary['ratio_lock_2']:.2f}.",
        f"- Pipelined with 4 workers against lock step with 2 (evaluate_parallel's defaults): "
        f"**{summary['pipelined_4_vs_lock_2']:.2f}x** the env steps/s; against the best lock-step case: "
        f"{summary['pipelined_4_vs_best_lock']:.2f}x.",
        "",
        f"{machine_line(machine)}; commit `{machine['git_commit']}`; load average {load0} at start, "
        f"{machine['load_average']} at end{f' ({args.note})' if args.note else ''}.",
        "",
        f"Each case ran {args.repeats} time(s); {args.episodes} episodes of horizon {args.horizon} per case. "
        f"Command: `{cmd}`",
    ]  # fmt: skip
    atomic_write_text(out.with_suffix(".md"), "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
