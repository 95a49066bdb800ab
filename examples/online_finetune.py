"""Online fine-tuning of the VIOLA Sorting policy: an RL path vs filtered BC at equal env steps.

The default RL path is AWR (``method="awr"``: the BC policy refitted to every online episode, weighted by
advantage under a learned state value), the one that improved the policy here; ``--methods ibrl`` runs IBRL,
which lost every episode at this budget (``results/online_finetune_sorting.md``).

Reads the checkpoint that examples/bc_sorting.py wrote (named in its ``results.json``; a quick one is trained
when there is none),
evaluates on fixed Canonical initial states, fine-tunes, evaluates on the same states again, and writes
``results.json`` and ``success_vs_steps.png`` (with the ``plots`` extra, matplotlib) into ``--out``.

    python examples/online_finetune.py --quick        # smoke run
    python examples/online_finetune.py                # the default budget for a 2-core CPU
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from viola_rl import plots
from viola_rl.agents.online import OnlineFinetuner
from viola_rl.agents.viola import VIOLA
from viola_rl.args import help_field, parse_dataclass
from viola_rl.atomic import atomic_write_json, atomic_write_text
from viola_rl.evaluation.parallel import evaluate_parallel
from viola_rl.evaluation.results import ResultsFile, model_record
from viola_rl.evaluation.stats import wilson_interval


@dataclass
class Args:
    bc_results: str = help_field(
        "outputs/bc_sorting/cpu/results.json",
        "results.json of examples/bc_sorting.py: names the model and the demonstrations (with proposals) it "
        "trained on. Missing: a quick BC policy is trained first (examples/bc_sorting.py --quick)",
    )
    bc_checkpoint: str = help_field("", "VIOLA.save() file (overrides the one named in --bc-results)")
    dataset: str = help_field(
        "", "robomimic-layout HDF5 demos with obs/proposals (overrides the one named in --bc-results)"
    )
    out: str = help_field(
        "outputs/online_finetune",
        "output folder (checkpoints, per-episode results, results.json, success_vs_steps.png); a re-run "
        "resumes every stage from what is there",
    )
    frames: int = help_field(
        8_000,
        "env steps of fine-tuning per method. With 50 evaluation episodes the whole run (3 evaluations, 2 "
        "fine-tunings) is sized for about 90 min on 2 CPU cores: AWR and filtered BC collect and update at "
        "about 19 frames/s, IBRL at about 8 (results/finetune_throughput.md, results/online_finetune_sorting.md)",
    )
    eval_episodes: int = help_field(
        50, "episodes on fixed Canonical initial states (run 0, scenes 0..N-1), before and after"
    )
    horizon: int = help_field(
        600, "episode length in env steps while collecting and evaluating (the cpu-preset BC policy's "
        "successes take 260-600)",
    )  # fmt: skip
    workers: int = help_field(2, "environment worker processes, for collection and for evaluation")
    methods: str = help_field(
        "awr,filtered_bc",
        "comma-separated methods to run from the same BC checkpoint: awr, filtered_bc, ibrl",
    )
    actor_pretrain_steps: int = help_field(
        2000,
        "IBRL warm start: MSE steps that fit the RL actor to the demo actions before any env step (about 30 "
        "passes over the demos). Without it a fresh actor, scored by an untrained critic, was preferred to the "
        "BC proposal in 83-89 %% of the TD-target picks of the first 400 updates; 0 runs IBRL as published",
    )
    critic_pretrain_steps: int = help_field(
        1000, "IBRL warm start: critic-only TD steps on demo batches, after the actor's"
    )
    actor_bc_alpha: float = help_field(
        0.0,
        "IBRL: > 0 regularises the RL actor as TD3+BC does (-alpha * Q / mean|Q| + MSE to demo actions; "
        "TD3+BC's alpha is 2.5); 0 keeps IBRL's actor loss",
    )
    residual_scale: float = help_field(
        0.0,
        "IBRL: > 0 makes the RL actor a residual correction of the BC proposal, of at most this much per action "
        "dimension (zero at the start, so fine-tuning starts from the BC policy itself); 0 keeps IBRL's own actor",
    )
    bootstrap: Literal["ibrl", "ibrl_soft", "td3"] = help_field(
        "ibrl",
        "IBRL: how acting and the TD target pick the action: ibrl (the critic's choice between the BC and RL "
        "proposals), ibrl_soft, or td3 (the RL proposal alone; with --residual-scale, residual RL)",
    )
    cql_alpha: float = help_field(
        0.0,
        "IBRL: > 0 adds a conservative (Cal-QL) term of this weight to the critic loss; 0 keeps IBRL's critic",
    )
    il_samples: int = help_field(1, "IBRL: BC proposals per state that the critic chooses among (IBRL: 1)")
    rl_proposal: bool = help_field(
        True,
        "IBRL: whether the RL actor proposes; --no-rl-proposal: no RL actor, the critic picks the best of "
        "--il-samples BC draws, for acting and in the TD target (EMaQ's operator), and the actor warm start "
        "is skipped",
    )
    awr_beta: float = help_field(
        1.0, "AWR: temperature of the advantage weights, in units of the batch's advantage spread"
    )
    self_imitation: bool = help_field(
        False, "IBRL: each update also takes filtered BC's step on the BC head (demos + successful episodes)"
    )
    seed: int = help_field(
        0,
        "seed of fine-tuning (network initialisation, exploration, the collection envs' scenes); the evaluation "
        "scenes are the stored ones whatever the seed. Give each seed its own --out",
    )
    deterministic: bool = help_field(
        False,
        "act with the most probable mixture mode instead of sampling, in every evaluation (the paper sampled)",
    )
    quick: bool = help_field(False, "smoke run: 200 frames, 2 eval episodes, horizon 40")


def parse_args(argv: list[str] | None = None) -> Args:
    """The command line of ``Args`` (each field's help is its ``--help`` text); ``--quick`` shrinks the budget."""
    args = parse_dataclass(
        Args, argv, description=__doc__, example="python examples/online_finetune.py --quick"
    )
    if args.quick:
        args.frames, args.eval_episodes, args.horizon = 200, 2, 40
    return args


def _eval_point(x: float, result: dict, label: str) -> plots.Series:
    """One fixed-scene evaluation as a point at ``x`` with the 95 % Wilson interval of its success rate."""
    n = int(result["n_episodes"])
    lo, hi = wilson_interval(round(result["success_rate"] * n), n)
    return plots.Series([x], [result["success_rate"]], [lo], [hi], label=label)


def draw_curve(results: dict, path: Path) -> Path | None:
    """Success rate against env steps of fine-tuning (:func:`viola_rl.plots.success_curve`), one colour per
    method: the online episodes' success (trailing mean over 20 episodes, exploration on) as a line, and the
    evaluation on the fixed scenes before (step 0) and after as points with 95 % Wilson intervals. None
    without matplotlib."""
    before = results["bc_before"]
    lines, points = {}, {"BC": _eval_point(0.0, before, "BC policy before fine-tuning (fixed-scene eval)")}
    for name, v in results["methods"].items():
        x, y = v["train_curve"]["frames"], v["train_curve"]["success"]
        if x:
            lines[name] = plots.Series(
                x, plots.running_mean(y, 20), label=f"{name}: online episodes (mean of 20)"
            )
        after = v["after"]["success_rate"]
        label = f"{name}: fixed-scene eval, {100 * before['success_rate']:.0f}% -> {100 * after:.0f}%"
        points[name] = _eval_point(float(v["frames"]), v["after"], label)
    return plots.success_curve(lines, path, points=points, xlabel="env steps of fine-tuning",
                               title="Online fine-tuning on Sorting Canonical")  # fmt: skip


def markdown(results: dict) -> str:
    """The before/after table of one run."""
    a, b = results["args"], results["bc_before"]
    rows = [
        f"# Online fine-tuning on Sorting Canonical ({a['eval_episodes']} fixed scenes, horizon {a['horizon']})",
        "",
        f"From `{a['bc_checkpoint']}`; {a['frames']} env steps of fine-tuning per method, {a['workers']} workers;"
        f" {'greedy' if a['deterministic'] else 'sampled'} actions in every evaluation (IBRL: sampled BC proposal vs RL actor"
        " mean, no exploration noise).",
        "",
        "| method | env steps | online episodes (successes) | success before | success after | gain (points) "
        "| fine-tune env steps/s | eval env steps/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, v in results["methods"].items():
        fps = v["finetune_frames_per_s"]
        eps = v["after"]["env_steps_per_s"]
        rows.append(
            f"| {name} | {v['frames']} | {v['online_episodes']} ({v['online_successes']}) "
            f"| {100 * b['success_rate']:.0f}% ({b['n_episodes']} eps) | {100 * v['after']['success_rate']:.0f}% "
            f"({v['after']['n_episodes']} eps) | {v['gain_points']:+.0f} | {'-' if fps is None else f'{fps:.2f}'} "
            f"| {'-' if eps is None else f'{eps:.1f}'} |"
        )
    rows += ["", "Stage times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in results["times_s"].items()), ""]
    return "\n".join(rows)


def bc_starting_point(args: Args) -> tuple[str, str]:
    """(checkpoint, dataset) of the BC policy to start from; trains a quick one when none exists."""
    results = Path(args.bc_results)
    if not (args.bc_checkpoint and args.dataset) and not results.exists():
        quick = Path("outputs/bc_sorting/quick/results.json")
        if not quick.exists():
            logging.info("%s not found: training a quick BC policy (examples/bc_sorting.py --quick)", results)
            script = Path(__file__).with_name("bc_sorting.py")
            subprocess.run([sys.executable, str(script), "--quick"], check=True)
        results = quick
    named = json.loads(results.read_text()) if results.exists() else {}
    # results.json of older runs does not name them: the model and the one dataset sit beside it
    model = named.get("model_path") or str(results.with_name("model.pt"))
    dataset = named.get("dataset") or str(next(results.parent.glob("*.hdf5"), ""))
    return args.bc_checkpoint or model, args.dataset or dataset


def evaluate(agent, args: Args, results: Path, model_path: str | None = None) -> dict:
    """Success on the fixed Canonical scenes, resumable (one JSONL line per episode in ``results``).

    The same action mode on both sides of the comparison: sampled by default (the paper's protocol), the BC
    policy before, and after fine-tuning IBRL's pick between a sampled BC proposal and the RL actor's mean
    (no exploration noise) and filtered BC's samples; ``--deterministic`` takes the mixture mode everywhere."""
    summary = evaluate_parallel(
        agent, "sorting", ["canonical"], runs=[0], episodes=args.eval_episodes, results_path=results,
        num_workers=args.workers, horizon=args.horizon, deterministic=args.deterministic, model_path=model_path,
        progress_bar=True,
    )  # fmt: skip
    s = summary["variants"]["canonical"]
    return {
        "success_rate": s["success_mean"],
        "n_episodes": sum(s["episodes_per_run"].values()),
        "mean_episode_length": s["mean_length"],
        "results_file": str(results),
        "env_steps_per_s": summary["timing"].get("canonical", {}).get("steps_per_s"),
    }


def reuse_bc_evaluation(args: Args, bc: VIOLA, target: Path) -> None:
    """Start from examples/bc_sorting.py's own evaluation of the same checkpoint when it used this protocol
    (same scenes from 0, sampled, same horizon, same evaluator and seed): it is the 'before' column."""
    source = Path(args.bc_results).with_name(f"eval_canonical_h{args.horizon}_sampled.jsonl")
    if target.exists() or args.deterministic or not source.exists():
        return
    head = ResultsFile(source).header or {}
    if head.get("model_sha256") == model_record(bc, args.bc_checkpoint)["model_sha256"]:
        shutil.copyfile(source, target)
        logging.info("reusing %s as the evaluation before fine-tuning", source)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    args.bc_checkpoint, args.dataset = bc_starting_point(args)
    tag = f"{'greedy' if args.deterministic else 'sampled'}_h{args.horizon}"
    # stage times add up over re-runs (a resumed stage costs only what is left); speeds of earlier calls are kept
    previous = json.loads((out / "results.json").read_text()) if (out / "results.json").exists() else {}
    # (kept in stage_times.json as each stage ends, so a killed call's finished stages keep their times)
    stage_file = out / "stage_times.json"
    times: dict[str, float] = json.loads(stage_file.read_text()) if stage_file.exists() else {}
    times = {**previous.get("times_s", {}), **times}

    def timed(stage: str, t0: float) -> float:
        """Add the seconds since ``t0`` to ``stage``; returns them."""
        seconds = time.perf_counter() - t0
        times[stage] = times.get(stage, 0.0) + seconds
        atomic_write_json(stage_file, times)
        return seconds

    # ---- 1. the starting BC policy on the fixed evaluation scenes
    bc = VIOLA.load(args.bc_checkpoint)
    reuse_bc_evaluation(args, bc, out / f"before_bc_{tag}.jsonl")
    t0 = time.perf_counter()
    before = evaluate(bc, args, out / f"before_bc_{tag}.jsonl", args.bc_checkpoint)
    timed("eval_before_s", t0)
    earlier = previous.get("bc_before", {})
    before["env_steps_per_s"] = before["env_steps_per_s"] or earlier.get("env_steps_per_s")
    results = {"args": dataclasses.asdict(args), "bc_before": before, "methods": {}}

    # ---- 2. fine-tune each method from the same checkpoint at the same env-step budget, then evaluate
    for method in args.methods.split(","):
        ckpt = out / method
        if (ckpt / "online.pt").exists():  # an interrupted or finished run: continue it (buffers included)
            agent = OnlineFinetuner.load(ckpt)
        else:
            agent = OnlineFinetuner(VIOLA.load(args.bc_checkpoint), "sorting", args.dataset, method=method,
                                    horizon=args.horizon, num_workers=args.workers,
                                    actor_pretrain_steps=args.actor_pretrain_steps if args.rl_proposal else 0,
                                    critic_pretrain_steps=args.critic_pretrain_steps,
                                    actor_bc_alpha=args.actor_bc_alpha or None,
                                    residual_scale=args.residual_scale or None, bootstrap=args.bootstrap,
                                    cql_alpha=args.cql_alpha, il_samples=args.il_samples,
                                    rl_proposal=args.rl_proposal,
                                    self_imitation=args.self_imitation, awr_beta=args.awr_beta,
                                    seed=args.seed)  # fmt: skip
        if not agent.demos_loaded:  # encode the demos into the offline buffer (timed apart from learning)
            t0 = time.perf_counter()
            agent.load_demos()
            timed(f"load_demos_{method}_s", t0)
        if agent.pretrain_metrics is None:  # IBRL's warm start on the demos (a no-op for filtered BC)
            t0 = time.perf_counter()
            agent.warm_start()
            timed(f"warm_start_{method}_s", t0)
        start_frames, t0 = agent.frames, time.perf_counter()
        agent.learn(args.frames, checkpoint_dir=ckpt, checkpoint_every=max(args.frames // 8, 1))
        learn_s = timed(f"finetune_{method}_s", t0)
        if agent.frames > start_frames:
            agent.save(ckpt)
        t0 = time.perf_counter()
        after = evaluate(agent, args, out / f"after_{method}_{agent.frames}frames_{tag}.jsonl")
        timed(f"eval_{method}_s", t0)
        earlier = previous.get("methods", {}).get(method, {})
        after["env_steps_per_s"] = after["env_steps_per_s"] or earlier.get("after", {}).get("env_steps_per_s")
        new = agent.frames - start_frames
        fps = new / learn_s if new else earlier.get("finetune_frames_per_s")
        results["methods"][method] = {
            "after": after, "gain_points": 100 * (after["success_rate"] - before["success_rate"]),
            "frames": agent.frames, "updates": agent.updates, "online_episodes": agent.episodes,
            "online_successes": int(sum(agent.curve["success"])), "warm_start": agent.pretrain_metrics,
            # collection + updates, measured in the call that collected the frames (demo encoding not counted)
            "finetune_frames_per_s": fps, "train_curve": agent.curve,
        }  # fmt: skip
    results["times_s"] = times

    # ---- 3. report
    atomic_write_json(out / "results.json", results)
    atomic_write_text(out / "results.md", markdown(results))
    draw_curve(results, out / "success_vs_steps.png")
    logging.info(
        "before %.2f | %s",
        before["success_rate"],
        ", ".join(f"{k} {v['after']['success_rate']:.2f}" for k, v in results["methods"].items()),
    )


if __name__ == "__main__":
    main()
