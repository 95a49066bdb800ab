"""Evaluation throughput: env steps/s of the parallel evaluator with policy inference vs. env-only.

    MUJOCO_GL=egl python benchmarks/eval_throughput.py --workers 2 --episodes 8 --horizon 100 --repeats 2

Every case runs the same loop (:func:`viola_rl.evaluation.parallel.run_episodes`: ParallelEnv workers, the
paper's warm-up, per-worker resets) on the same stored Sorting scenes. "Env only" replaces the policy by uniform
random actions (no inference): the render-bound limit. The policy cases query an untrained VIOLA of the ``cpu``
preset's size (64 px, K=10, history 5; an untrained policy never succeeds, so every case plays the same number
of steps), batched over the workers, with the proposals it acts with everywhere else
(``VIOLA.get_proposal_module()``: the shipped sim RPN on frames upsampled to its 128 px training size).

Cases: ``evaluate_parallel``'s defaults (the parent blocks on the worker pipes, the policy uses every core);
one inference thread; the proposal network inside the env workers (``proposals_in_workers=True``); and the
evaluator as it was until 2026-12-14 (TorchRL's shared-memory buffers, whose parent busy-polls the workers,
and one inference thread), with the env-only rate under that same busy-polling parent. Steps/s counts every
env step (warm-up included) over the loop time; env construction is excluded. The policy column is the mean
wall time of one batched ``predict`` call inside the loop, and "of which proposals" the time of the agent's
proposal module in it. The loop runs in lock step (the workers wait for the policy), so the ratio is the env
step's time over the env step's plus the policy's; the Markdown gives that split and the time 0.80 would leave
the policy (a quarter of the env-only step). Writes ``results/eval_throughput.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from viola_rl.atomic import atomic_write_json, atomic_write_text
from viola_rl.hardware import machine_info, machine_line

log = logging.getLogger("eval_throughput")
#: the envs as they were before render qualities and the fast controller (the issue's "today's")
FULL = {"render_quality": "full", "fast_controller": False}


def _case(
    policy,
    task: str,
    variant: str,
    workers: int,
    episodes: int,
    horizon: int,
    size: int,
    props=None,
    threads: int | None = None,
    spin_wait: bool | None = None,
    env: dict | None = None,
    pipeline: bool = False,
) -> dict:
    from viola_rl.evaluation.engine import WARMUP_STEPS
    from viola_rl.evaluation.parallel import deal_scenes, run_episodes, stored_scenes, worker_env_fn

    specs = stored_scenes(task, variant, [0], episodes)
    queues = deal_scenes(specs, workers)
    fns = [
        worker_env_fn(task, variant, size, horizon + WARMUP_STEPS, q, *(props or ()), **(env or {}))
        for q in queues
    ]
    records: list[dict] = []
    timed = _Timed(policy)
    props_timer = getattr(policy, "proposal_module", None)
    props_s0 = props_timer.seconds if isinstance(props_timer, _TimedModule) else None
    timing = run_episodes(timed, fns, queues, horizon=horizon, on_episode=lambda s, r: records.append(r),
                          inference_threads=threads, spin_wait=spin_wait, pipeline=pipeline)  # fmt: skip
    timing["episodes"] = len(records)
    timing["policy_ms_per_batched_step"] = 1000 * timed.seconds / max(timed.calls, 1)
    if props_s0 is not None:  # proposals computed in this process (not in the env workers)
        timing["proposal_ms_per_batched_step"] = 1000 * (props_timer.seconds - props_s0) / max(timed.calls, 1)
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in timing.items()}


class _TimedModule(torch.nn.Module):
    """Times the calls of a module (the agent's proposal module: its share of each batched step)."""

    def __init__(self, module: torch.nn.Module) -> None:
        super().__init__()
        self.module, self.seconds = module, 0.0

    def forward(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = self.module(*args, **kwargs)
        self.seconds += time.perf_counter() - t0
        return out


class _Timed:
    """Wraps a policy's ``predict`` to time it (one batched call per env step of the workers)."""

    def __init__(self, policy) -> None:
        self.policy, self.seconds, self.calls = policy, 0.0, 0

    def predict(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = self.policy.predict(*args, **kwargs)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="sorting")
    p.add_argument("--variant", default="canonical")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--horizon", type=int, default=40)
    p.add_argument("--repeats", type=int, default=2, help="rounds over all cases, in alternating order")
    p.add_argument("--preset", default="cpu", help="agent preset whose model sizes are benchmarked")
    p.add_argument("--out", default="results/eval_throughput")
    p.add_argument("--note", default="", help="free text stored with the results (e.g. machine load)")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from viola_rl.agents.viola import VIOLA
    from viola_rl.evaluation.engine import RandomPolicy
    from viola_rl.evaluation.parallel import worker_proposals

    agent = VIOLA(args.task, None, args.preset, logger=None)
    k = agent.policy_config.num_proposals
    agent.get_proposal_module()  # what evaluation proposes with (shipped RPN, upsampled frames)
    size = agent.policy_config.image_size
    load0 = os.getloadavg()
    rand = RandomPolicy(agent.policy_config.action_dim)
    cases = {  # name: (policy, label, extra _case kwargs)
        "env_only": (rand, "env only (random actions)", {}),
        "env_only_spin_wait": (rand, "env only, TorchRL's spin-waiting parent (use_buffers=True)", {"spin_wait": True}),
        "viola": (agent, f"VIOLA ({args.preset} size): evaluate_parallel's defaults", {}),
        "viola_1_thread": (agent, "VIOLA, 1 inference thread", {"threads": 1}),
        "viola_proposals_in_workers": (agent, "VIOLA, proposals in the env workers", {"props": worker_proposals(agent)}),
        "viola_before": (agent, "VIOLA, as evaluated until 2026-12-14 (spin-wait, 1 thread)",
                         {"spin_wait": True, "threads": 1}),
        "env_only_full": (rand, "env only, robosuite's meshes and OSC (before render quality / fast OSC)",
                          {"env": FULL}),
        "viola_full": (agent, "VIOLA, evaluate_parallel's defaults, robosuite's meshes and OSC", {"env": FULL}),
    }  # fmt: skip
    # time the parent's proposals (after worker_proposals above took the module itself for the workers' case)
    agent.proposal_module = _TimedModule(agent.get_proposal_module())
    threads0 = torch.get_num_threads()
    rounds: dict[str, list[dict]] = {name: [] for name in cases}
    for r in range(args.repeats):  # alternate the order: the first cases of a process run measurably slower
        for name in list(cases) if r % 2 == 0 else list(cases)[::-1]:
            policy, _label, kw = cases[name]
            torch.set_num_threads(threads0)  # run_episodes sets the process's threads; start each case equal
            rounds[name].append(_case(policy, args.task, args.variant, args.workers, args.episodes, args.horizon,
                                      size, **kw))  # fmt: skip
            log.info("round %d %s: %.2f env steps/s", r, name, rounds[name][-1]["steps_per_s"])
    measured = {}
    for name, runs in rounds.items():  # totals over the rounds: steps/s = all steps / all seconds
        steps, secs = sum(x["env_steps"] for x in runs), sum(x["seconds"] for x in runs)
        policy_ms = sum(x["policy_ms_per_batched_step"] for x in runs) / len(runs)
        measured[name] = {
            "env_steps": steps, "seconds": round(secs, 3), "steps_per_s": round(steps / secs, 3),
            "policy_ms_per_batched_step": round(policy_ms, 3), "inference_threads": runs[0]["inference_threads"],
            "steps_per_s_per_round": [x["steps_per_s"] for x in runs],
        }  # fmt: skip
        if "proposal_ms_per_batched_step" in runs[0]:
            measured[name]["proposal_ms_per_batched_step"] = round(
                sum(x["proposal_ms_per_batched_step"] for x in runs) / len(runs), 3
            )
    env_rate = measured["env_only"]["steps_per_s"]
    ratio = measured["viola"]["steps_per_s"] / env_rate
    # lock step: a batched step costs the workers' step plus the policy call (the workers wait for it), so
    # ratio = env round / (env round + policy round), and 0.8 leaves the policy a quarter of the env round
    env_round_ms = 1000 * args.workers / env_rate
    policy_round_ms = 1000 * args.workers / measured["viola"]["steps_per_s"] - env_round_ms
    budget = {
        "env_round_ms": round(env_round_ms, 2),
        "policy_round_ms": round(policy_round_ms, 2),
        "policy_budget_ms_for_target": round(0.25 * env_round_ms, 2),
        "policy_call_ms": measured["viola"]["policy_ms_per_batched_step"],
        "proposal_ms": measured["viola"].get("proposal_ms_per_batched_step"),
    }
    result = {
        "task": args.task, "variant": args.variant, "workers": args.workers, "episodes": args.episodes,
        "horizon": args.horizon, "image_size": size, "num_proposals": k, "history": agent.policy_config.history,
        "preset": args.preset, "cases": measured, "labels": {n: c[1] for n, c in cases.items()},
        "ratio": round(ratio, 3), "target_ratio": 0.8, "meets_target": ratio >= 0.8, "lock_step_budget": budget,
        "ratio_before_vs_spin_env_only": round(
            measured["viola_before"]["steps_per_s"] / measured["env_only_spin_wait"]["steps_per_s"], 3),
        "speedup_vs_before": round(measured["viola"]["steps_per_s"] / measured["viola_before"]["steps_per_s"], 3),
        "speedup_vs_full_envs": round(measured["viola"]["steps_per_s"] / measured["viola_full"]["steps_per_s"], 3),
        "machine": {**machine_info(), "torch_threads": threads0, "loadavg_start": load0,
                    "loadavg_end": os.getloadavg()},
        "note": args.note or "CPU shared with other processes; see loadavg",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }  # fmt: skip
    out = Path(args.out)
    atomic_write_json(out.with_suffix(".json"), result, indent=2)
    md = [
        f"# Evaluation throughput ({args.task}/{args.variant}, {args.workers} workers, {size} px)",
        "",
        "| case | env steps | seconds | env steps/s | per round | policy ms / batched step | of which proposals "
        "| threads |",
        "|---|---:|---:|---:|---|---:|---:|---:|",
        *[f"| {cases[n][1]} | {c['env_steps']} | {c['seconds']} | {c['steps_per_s']} | "
          f"{' / '.join(f'{v:.1f}' for v in c['steps_per_s_per_round'])} | "
          f"{c['policy_ms_per_batched_step'] if cases[n][0] is agent else '-'} | "
          f"{c.get('proposal_ms_per_batched_step') or '-'} | {c['inference_threads']} |"
          for n, c in measured.items()],
        "",
        f"Ratio with policy (evaluate_parallel's defaults) / env only: **{ratio:.2f}** (target >= 0.80: "
        f"{'met' if ratio >= 0.8 else 'NOT met'}). Against the evaluator as it was before this change: "
        f"{result['speedup_vs_before']:.2f}x the env steps/s (its own ratio against its own env-only rate: "
        f"{result['ratio_before_vs_spin_env_only']:.2f}). Against the same evaluator in envs with robosuite's "
        f"meshes and OSC (`render_quality=\"full\", fast_controller=False`): **{result['speedup_vs_full_envs']:.2f}x**.",
        f"Lock step (the workers wait for the policy): a batched step took {env_round_ms:.1f} ms env only and "
        f"{policy_round_ms:.1f} ms more with the policy, whose call took {budget['policy_call_ms']:.1f} ms "
        f"({budget['proposal_ms'] or 0:.1f} of it proposals). 0.80 would leave the policy "
        f"{budget['policy_budget_ms_for_target']:.1f} ms (a quarter of the env step).",
        f"{machine_line(result['machine'])}; commit `{result['machine']['git_commit']}`, "
        f"load average {load0[0]:.1f} at start, {os.getloadavg()[0]:.1f} at end "
        f"({result['note']}).",
        "",
        f"Each case ran {args.repeats} times, the rounds in alternating order; steps/s is over all rounds.",
        "",
        "Command: `python benchmarks/eval_throughput.py "
        f"--workers {args.workers} --episodes {args.episodes} --horizon {args.horizon} --repeats {args.repeats}`",
    ]  # fmt: skip
    atomic_write_text(out.with_suffix(".md"), "\n".join(md) + "\n")
    log.info("env only %.2f steps/s, with policy %.2f steps/s, ratio %.2f", env_rate,
             measured["viola"]["steps_per_s"], ratio)  # fmt: skip


if __name__ == "__main__":
    main()
