"""Online fine-tuning of the VIOLA Sorting policy: an RL path vs filtered BC at equal env steps.

The default RL path is AWR (``method="awr"``: the BC policy refitted to every online episode, weighted by
advantage under a learned state value), the one that improved the policy here; ``--methods ibrl`` runs IBRL,
which lost every episode at this budget (``results/online_finetune_sorting.md``).

Reads the checkpoint that examples/bc_sorting.py wrote (named in its ``results.json``; a quick one is trained
when there is none), evaluates it on the fixed Canonical ``test`` scenes (runs 1 and 2: reported numbers only;
every setting here was chosen on ``val``, run 0; ``docs/evaluation.md``), fine-tunes each method from it at the
same env-step budget, evaluates each on the same scenes ``--eval-points`` times along the way, and writes
``results.json``, ``results.md`` (gains with McNemar's paired test over the scenes, the methods against each
other at equal env steps) and ``success_vs_steps.png`` (with the ``plots`` extra, matplotlib) into ``--out``.
Episodes last the task's Canonical horizon (1000 steps) while collecting and evaluating.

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
from viola_rl.evaluation.scenes import task_horizon
from viola_rl.evaluation.splits import episodes_per_run, runs_of
from viola_rl.evaluation.stats import format_p, paired_comparison, read_successes, wilson_interval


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
        "env steps of fine-tuning per method (what they cost: results/finetune_throughput.md for collection and "
        "updates, results/eval_throughput.md for each evaluation). The 'before' evaluation is bc_sorting.py's "
        "own when it used the same scenes and horizon (its default)",
    )
    eval_episodes: int = help_field(
        50, "episodes on the fixed Canonical scenes of --split at each evaluation, shared out over its runs "
        "(50 on test: scenes 0-24 of runs 1 and 2)",
    )  # fmt: skip
    split: Literal["test", "val"] = help_field(
        "test", "stored scenes to evaluate on: test (runs 1, 2) for reported numbers, val (run 0) for choices"
    )
    eval_points: int = help_field(
        1, "evaluations of each method during fine-tuning, equally spaced up to --frames (1: at the end only; "
        "4 or more draw a curve, each costs one evaluation)",
    )  # fmt: skip
    horizon: int | None = help_field(
        None, "episode length in env steps while collecting and evaluating (default: Sorting's Canonical "
        "horizon, 1000)",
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
    steer_shift: float = help_field(
        0.0,
        "IBRL: > 0 makes the RL actor steer the BC policy's mixture from the inside: shifts of its component "
        "weights and of each component's latent noise, by at most this many of the component's standard "
        "deviations (zero at the start: fine-tuning starts from the BC policy, sampling included); use it with "
        "--bootstrap td3 to act with the steered policy alone, and --actor-pretrain-steps 0",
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
    cql_precision: Literal["fp32", "auto"] = help_field(
        "fp32",
        "IBRL with --cql-alpha: precision of the conservative term's out-of-data Q values, most of an update's "
        "critic work: fp32, or auto (bf16 autocast where the hardware has bf16 kernels; the TD term and acting "
        "stay fp32)",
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
    if args.horizon is None:
        args.horizon = task_horizon("sorting", "canonical")
    for name in ("frames", "eval_episodes", "eval_points", "horizon"):
        if getattr(args, name) <= 0:
            raise SystemExit(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.eval_points > args.frames:
        raise SystemExit(f"--eval-points {args.eval_points} is more than --frames {args.frames}")
    return args


def eval_frames(args: Args) -> list[int]:
    """The fine-tuning env steps after which each method is evaluated: --eval-points equal steps to --frames."""
    return [args.frames * k // args.eval_points for k in range(1, args.eval_points + 1)]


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
    split = results.get("args", {}).get("split", "val")
    lines, points = {}, {"BC": _eval_point(0.0, before, f"BC policy before fine-tuning ({split} scenes)")}
    for name, v in results["methods"].items():
        x, y = v["train_curve"]["frames"], v["train_curve"]["success"]
        if x:
            lines[name] = plots.Series(
                x, plots.running_mean(y, 20), label=f"{name}: online episodes (mean of 20)"
            )
        evals = v.get("evals") or [{"frames": v["frames"], **v["after"]}]
        each = [_eval_point(float(e["frames"]), e, "") for e in evals]
        after = v["after"]["success_rate"]
        label = f"{name}: {split}-scene evals, {100 * before['success_rate']:.0f}% -> {100 * after:.0f}%"
        points[name] = plots.Series([p.x[0] for p in each], [p.y[0] for p in each], [p.lo[0] for p in each],
                                    [p.hi[0] for p in each], label=label)  # fmt: skip
    return plots.success_curve(lines, path, points=points, xlabel="env steps of fine-tuning",
                               title="Online fine-tuning on Sorting Canonical")  # fmt: skip


def markdown(results: dict) -> str:
    """The before/after table of one run."""
    a, b = results["args"], results["bc_before"]
    split = a.get("split", "val")
    rows = [
        f"# Online fine-tuning on Sorting Canonical ({a['eval_episodes']} fixed {split} scenes, horizon "
        f"{a['horizon']})",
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
    curve = [(name, e) for name, v in results["methods"].items() for e in v.get("evals", [])]
    if curve:
        rows += ["", f"Every evaluation on the same {split} scenes, paired with the BC policy's episodes on them "
                 "(McNemar's exact test on the scenes only one of the two solved):", "",
                 "| method | env steps | success | gain (points) | only after | only before | p |",
                 "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
        for name, e in curve:
            c = e["vs_before"]
            rows.append(f"| {name} | {e['frames']} | {100 * e['success_rate']:.0f}% ({e['n_episodes']}) "
                        f"| {c['gain_points']:+.0f} | {c['only_after']} | {c['only_before']} "
                        f"| {format_p(c['p'])} |")  # fmt: skip
    for pair in results.get("at_equal_steps", {}).get("pairs", []):
        if "before" in (pair["a"], pair["b"]):
            continue
        rows += ["", f"At {results['at_equal_steps']['frames']} env steps: {pair['a']} solved "
                 f"{pair['only_a']} scenes {pair['b']} did not, {pair['b']} {pair['only_b']} the other way "
                 f"(McNemar p {format_p(pair['mcnemar_p'])})."]  # fmt: skip
    rows += ["", "Stage times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in results["times_s"].items()), ""]
    return "\n".join(rows)


def vs_before(before: Path, after: Path) -> dict:
    """One evaluation against the BC policy's on the scenes both have: gain and McNemar's exact test."""
    cmp = paired_comparison({"before": read_successes(before, "canonical"),
                             "after": read_successes(after, "canonical")}, baseline="before")  # fmt: skip
    pair = cmp["pairs"][0]
    return {"scenes": len(cmp["scenes"]), "gain_points": cmp["methods"]["after"]["gain_points"],
            "only_before": pair["only_a"], "only_after": pair["only_b"], "p": pair["mcnemar_p"]}  # fmt: skip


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
    """Success on the fixed Canonical scenes of ``--split``, resumable (one JSONL line per episode in ``results``).

    The same action mode on both sides of the comparison: sampled by default (the paper's protocol), the BC
    policy before, and after fine-tuning IBRL's pick between a sampled BC proposal and the RL actor's mean
    (no exploration noise) and filtered BC's samples; ``--deterministic`` takes the mixture mode everywhere."""
    runs = runs_of(args.split)
    summary = evaluate_parallel(
        agent, "sorting", ["canonical"], runs=runs, episodes=episodes_per_run(args.eval_episodes, args.split), results_path=results,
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
    (same split and scenes, sampled, same horizon, same evaluator and seed): it is the 'before' column."""
    source = Path(args.bc_results).with_name(f"eval_canonical_{args.split}_h{args.horizon}_sampled.jsonl")
    if target.exists() or args.deterministic or not source.exists():
        return
    kept = ResultsFile(source)
    per_run = episodes_per_run(args.eval_episodes, args.split)
    scenes = {(r, e) for r in runs_of(args.split) for e in range(per_run)}
    same_scenes = {(int(r["run"]), int(r["episode"])) for r in kept.episodes} == scenes
    if (
        same_scenes
        and (kept.header or {}).get("model_sha256") == model_record(bc, args.bc_checkpoint)["model_sha256"]
    ):
        shutil.copyfile(source, target)
        logging.info("reusing %s as the evaluation before fine-tuning", source)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    args.bc_checkpoint, args.dataset = bc_starting_point(args)
    tag = f"{args.split}_{'greedy' if args.deterministic else 'sampled'}_h{args.horizon}"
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
                                    steer_shift=args.steer_shift or None,
                                    cql_alpha=args.cql_alpha, cql_precision=args.cql_precision,
                                    il_samples=args.il_samples,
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
        start_frames, learn_s, evals = agent.frames, 0.0, []
        for target in eval_frames(args):  # fine-tune up to each evaluation point, then evaluate there
            record = ckpt / f"eval_{target}.json"  # written once the point's evaluation is complete
            if record.exists():  # a re-run: the agent may already be past this point
                evals.append(json.loads(record.read_text()))
                continue
            t0 = time.perf_counter()
            agent.learn(target, checkpoint_dir=ckpt, checkpoint_every=max(args.frames // 8, 1))
            learn_s += timed(f"finetune_{method}_s", t0)
            agent.save(ckpt)
            t0 = time.perf_counter()
            file = out / f"after_{method}_{target}frames_{tag}.jsonl"
            e = {"frames": agent.frames, **evaluate(agent, args, file)}
            e["vs_before"] = vs_before(out / f"before_bc_{tag}.jsonl", file)
            timed(f"eval_{method}_s", t0)
            atomic_write_json(record, e)
            evals.append(e)
        after = evals[-1]
        earlier = previous.get("methods", {}).get(method, {})
        after["env_steps_per_s"] = after["env_steps_per_s"] or earlier.get("after", {}).get("env_steps_per_s")
        new = agent.frames - start_frames
        fps = new / learn_s if new else earlier.get("finetune_frames_per_s")
        results["methods"][method] = {
            "after": after, "evals": evals, "gain_points": 100 * (after["success_rate"] - before["success_rate"]),
            "frames": agent.frames, "updates": agent.updates, "online_episodes": agent.episodes,
            "online_successes": int(sum(agent.curve["success"])), "warm_start": agent.pretrain_metrics,
            # collection + updates, measured in the call that collected the frames (demo encoding not counted)
            "finetune_frames_per_s": fps, "train_curve": agent.curve,
        }  # fmt: skip
    # the methods against each other (and the BC policy) on the scenes they share, at the same env steps
    last = {m: Path(v["after"]["results_file"]) for m, v in results["methods"].items()}
    results["at_equal_steps"] = {
        "frames": args.frames,
        **paired_comparison({"before": read_successes(out / f"before_bc_{tag}.jsonl", "canonical"),
                             **{m: read_successes(f, "canonical") for m, f in last.items()}},
                            baseline="before"),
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
