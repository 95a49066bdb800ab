"""Evaluation throughput against the number of env workers, in lock step, each round on its own.

Question: on a machine with few cores, do more env workers than cores evaluate faster? While the policy acts
for one batch in lock step, every worker waits; with more workers each policy call serves more env steps,
and the workers' renders overlap. The cases are ``run_episodes`` as ``evaluate_parallel`` runs it by default
(lock step, its inference threads), VIOLA of the ``cpu`` preset's size (random weights, the shipped sim RPN on
upsampled frames) on the same stored Sorting scenes, with each worker count in ``--workers``. The rounds
alternate their order, and each round's rate is kept, so the spread between rounds is in the table.

    python benchmarks/eval_workers.py --workers 2 4 --episodes 8 --horizon 100 --repeats 3 --out results/eval_workers

Writes ``<out>.json`` and ``<out>.md``.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_throughput import _case  # noqa: E402  (the same timed case as benchmarks/eval_throughput.py)

from viola_rl.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from viola_rl.hardware import git_commit, load_average, machine_info, machine_line  # noqa: E402

log = logging.getLogger("eval_workers")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="sorting")
    p.add_argument("--variant", default="canonical")
    p.add_argument("--workers", type=int, nargs="+", default=[2, 4])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--out", default="results/eval_workers")
    p.add_argument("--note", default="")
    args = p.parse_args(argv)
    if any(w < 1 for w in args.workers) or args.repeats < 1 or args.episodes < max(args.workers):
        p.error("need --workers >= 1, --repeats >= 1 and --episodes >= the largest worker count")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from viola_rl.agents.viola import VIOLA

    commit = git_commit()  # read before the run: a commit landing meanwhile is not the code that ran
    agent = VIOLA(args.task, None, args.preset, logger=None)
    agent.get_proposal_module()
    size = agent.policy_config.image_size
    load0 = load_average()
    threads0 = torch.get_num_threads()
    rounds: dict[int, list[dict]] = {w: [] for w in args.workers}
    for r in range(args.repeats):
        for w in args.workers if r % 2 == 0 else args.workers[::-1]:
            torch.set_num_threads(threads0)
            rounds[w].append(_case(agent, args.task, args.variant, w, args.episodes, args.horizon, size))
            log.info("round %d, %d workers: %.2f env steps/s", r, w, rounds[w][-1]["steps_per_s"])
    measured = {}
    for w, runs in rounds.items():
        steps, secs = sum(x["env_steps"] for x in runs), sum(x["seconds"] for x in runs)
        per_round = [x["steps_per_s"] for x in runs]
        measured[str(w)] = {
            "workers": w, "env_steps": steps, "seconds": round(secs, 3), "steps_per_s": round(steps / secs, 3),
            "per_round": per_round, "min": min(per_round), "max": max(per_round),
            "pipelined": runs[0]["pipelined"], "inference_threads": runs[0]["inference_threads"],
            "policy_ms_per_call": round(statistics.mean(x["policy_ms_per_batched_step"] for x in runs), 3),
        }  # fmt: skip
    base = measured[str(args.workers[0])]
    machine = {**machine_info(), "git_commit": commit}
    result = {"args": vars(args), "cases": measured, "machine": machine, "load_average_start": load0}
    out = Path(args.out)
    atomic_write_json(out.with_suffix(".json"), result, indent=2)
    cmd = " ".join(["python benchmarks/eval_workers.py", *(sys.argv[1:] if argv is None else argv)])
    md = [
        f"# Evaluation throughput against env workers, lock step ({args.task}/{args.variant}, {size} px)",
        "",
        f"| workers | env steps/s (all rounds) | per round | vs {args.workers[0]} workers | policy ms / call "
        "| inference threads |",
        "|---:|---:|---|---:|---:|---:|",
        *[f"| {c['workers']} | {c['steps_per_s']} | {' / '.join(f'{x:.1f}' for x in c['per_round'])} "
          f"| {c['steps_per_s'] / base['steps_per_s']:.2f}x | {c['policy_ms_per_call']} | {c['inference_threads']} |"
          for c in measured.values()],
        "",
        f"{machine_line(machine)}; commit `{commit}`; load average {load0} at start, {machine['load_average']} at "
        f"end{f' ({args.note})' if args.note else ''}.",
        "",
        f"Each worker count ran {args.repeats} round(s) of {args.episodes} episodes of horizon {args.horizon} "
        f"(the first {args.episodes} stored scenes of run 0, the `val` split), the rounds in alternating order. "
        f"Command: `{cmd}`",
    ]  # fmt: skip
    atomic_write_text(out.with_suffix(".md"), "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
