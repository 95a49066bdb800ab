"""Evaluation throughput: env steps/s of the parallel evaluator with policy inference vs. env-only.

    MUJOCO_GL=egl python benchmarks/eval_throughput.py --workers 2 --episodes 4 --horizon 40

Every case runs the same loop (:func:`viola_rl.evaluation.parallel.run_episodes`: ParallelEnv workers, the
paper's warm-up, per-worker resets) on the same stored Sorting scenes. "Env only" replaces the policy by uniform
random actions (no inference). The policy cases query an untrained VIOLA of the ``cpu`` preset's size (64 px,
K=10, history 5), batched over the workers, with the proposals it acts with everywhere else
(``VIOLA.get_proposal_module()``: the shipped sim RPN on frames upsampled to its 128 px training size):
once computed in the policy process (``evaluate_parallel``'s default) and once inside the env workers
(``proposals_in_workers=True``, :class:`viola_rl.envs.ProposalTransform`). Until 2026-12-14 this benchmark used a bare RPN on the
64 px frames, which costs less than the upsampled path that evaluation runs. Steps/s counts every env step
(warm-up included) over the loop time; env construction is excluded and reported separately. Writes
``results/eval_throughput.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

log = logging.getLogger("eval_throughput")


def _case(
    policy, task: str, variant: str, workers: int, episodes: int, horizon: int, size: int, props=None
) -> dict:
    from viola_rl.evaluation.parallel import WARMUP_STEPS, _deal, _env_fn, _scenes, run_episodes

    specs = _scenes(task, variant, [0], episodes)
    queues = _deal(specs, workers)
    fns = [_env_fn(task, variant, size, horizon + WARMUP_STEPS, q, *(props or ())) for q in queues]
    records: list[dict] = []
    timing = run_episodes(policy, fns, queues, horizon=horizon, on_episode=lambda s, r: records.append(r))
    timing["episodes"] = len(records)
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in timing.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="sorting")
    p.add_argument("--variant", default="canonical")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--horizon", type=int, default=40)
    p.add_argument("--preset", default="cpu", help="agent preset whose model sizes are benchmarked")
    p.add_argument("--out", default="results/eval_throughput")
    p.add_argument("--note", default="", help="free text stored with the results (e.g. machine load)")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from viola_rl.agents.viola import VIOLA
    from viola_rl.evaluation.parallel import RandomPolicy, worker_proposals

    agent = VIOLA(args.task, None, args.preset, logger=None)
    k = agent.policy_config.num_proposals
    agent.get_proposal_module()  # what evaluation proposes with (shipped RPN, upsampled frames)
    size = agent.policy_config.image_size
    load0 = os.getloadavg()
    env_only = _case(RandomPolicy(agent.policy_config.action_dim), args.task, args.variant, args.workers,
                     args.episodes, args.horizon, size)  # fmt: skip
    # what evaluate_parallel does by default: proposals in the policy process
    with_policy = _case(agent, args.task, args.variant, args.workers, args.episodes, args.horizon, size)
    # evaluate_parallel(proposals_in_workers=True): the proposal network runs in the env workers
    in_workers = _case(agent, args.task, args.variant, args.workers, args.episodes, args.horizon, size,
                       worker_proposals(agent))  # fmt: skip
    ratio = with_policy["steps_per_s"] / env_only["steps_per_s"]
    result = {
        "task": args.task, "variant": args.variant, "workers": args.workers, "episodes": args.episodes,
        "horizon": args.horizon, "image_size": size, "num_proposals": k, "history": agent.policy_config.history,
        "preset": args.preset, "env_only": env_only, "with_policy": with_policy,
        "with_policy_proposals_in_workers": in_workers, "ratio": round(ratio, 3),
        "ratio_proposals_in_workers": round(in_workers["steps_per_s"] / env_only["steps_per_s"], 3),
        "target_ratio": 0.8, "meets_target": ratio >= 0.8,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads(),
                    "loadavg_start": load0, "loadavg_end": os.getloadavg()},
        "note": args.note or "CPU shared with other processes; see loadavg",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out.with_suffix(".json"))
    md = [
        f"# Evaluation throughput ({args.task}/{args.variant}, {args.workers} workers, {size} px)",
        "",
        "| case | env steps | seconds | env steps/s | env build s |",
        "|---|---:|---:|---:|---:|",
        *[f"| {name} | {c['env_steps']} | {c['seconds']} | {c['steps_per_s']} | {c['build_s']} |"
          for name, c in (("env only (random actions)", env_only),
                          (f"VIOLA ({args.preset} size), proposals in the policy process (default)", with_policy),
                          (f"VIOLA ({args.preset} size), proposals in the env workers", in_workers))],
        "",
        f"Ratio with policy (default evaluator) / env only: **{ratio:.2f}** (target >= 0.80: "
        f"{'met' if ratio >= 0.8 else 'NOT met'}); with the proposals in the env workers: "
        f"{result['ratio_proposals_in_workers']:.2f}.",
        f"Machine: {os.cpu_count()} CPUs, load average {load0[0]:.1f} at start, {os.getloadavg()[0]:.1f} at end "
        f"({result['note']}).",
        "",
        "Command: `python benchmarks/eval_throughput.py "
        f"--workers {args.workers} --episodes {args.episodes} --horizon {args.horizon}`",
    ]  # fmt: skip
    tmp = out.with_name(f".{out.name}.md.tmp")
    tmp.write_text("\n".join(md) + "\n")
    os.replace(tmp, out.with_suffix(".md"))
    log.info("env only %.2f steps/s, with policy %.2f steps/s, ratio %.2f", env_only["steps_per_s"],
             with_policy["steps_per_s"], ratio)  # fmt: skip


if __name__ == "__main__":
    main()
