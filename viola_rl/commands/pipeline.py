"""``viola-rl pipeline``: one task end to end -- demos -> proposals -> behavioural cloning -> evaluation on the
fixed scenes -- as ``examples/bc_sorting.py``, ``bc_stacking.py`` and ``bc_kitchen.py`` run it. The success rate
it reports is on the ``test`` scenes (runs 1 and 2, ``docs/evaluation.md``); ``--split val`` evaluates on run 0,
the scenes for choices.

    viola-rl pipeline --task kitchen            # the cpu preset; the paper's horizon for the variant
    viola-rl pipeline --task stacking --quick   # the whole pipeline in a few minutes (success meaningless)

Everything goes to ``--out`` (default ``outputs/bc_<task>``); re-running reuses what exists (demos, proposals,
the trained model and the evaluation) and redoes only what is missing. Outputs: ``results.json``,
``learning_curve.png`` (with the ``plots`` extra, matplotlib), ``rollout.mp4``, ``model.pt``, training logs in
``runs/``. The task's own settings come from :func:`viola_rl.agents.presets.get_preset` (Kitchen: gradient
clip 0.1) and its evaluation horizon from the task (Canonical 1000 / 800 / 1500 steps for Sorting / Stacking /
Kitchen, +200 in the other variants), unless ``--eval-horizon`` is given; ``--quick`` keeps its preset's 20.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import h5py
import torch

from viola_rl import plots
from viola_rl.agents.presets import get_preset
from viola_rl.agents.viola import VIOLA
from viola_rl.args import dataclass_parser, help_field
from viola_rl.atomic import atomic_write_json
from viola_rl.data.collect import collect_demos
from viola_rl.evaluation.parallel import evaluate_parallel
from viola_rl.evaluation.results import ResultsFile, model_record
from viola_rl.evaluation.scenes import task_horizon
from viola_rl.evaluation.splits import episodes_per_run, runs_of
from viola_rl.modules.saved import load_weights_only
from viola_rl.proposals.base import ProposalModule
from viola_rl.proposals.dataset import propose_dataset, sim_rpn_source
from viola_rl.proposals.rpn import DEFAULT_WEIGHTS, find_sim_rpn_weights, pretrained_proposals

__all__ = ["Args", "POLICY_RPN_WEIGHTS", "evaluation_horizon", "main", "parse_args", "run"]

#: The RPN weights the demos are proposed with: the shipped v3 weights, not the current default ones (why, and the
#: retest on the test scenes: ``results/README.md``, "RPN weights"). Every task uses the same weights.
POLICY_RPN_WEIGHTS = DEFAULT_WEIGHTS.with_name("sim_rpn_v3.pt")


@dataclass
class Args:
    task: Literal["sorting", "stacking", "kitchen"] = help_field("sorting", "the task to run end to end")
    out: str | None = help_field(
        None, "folder of demos, model, logs and results, reused on re-runs (default: outputs/bc_<task>)"
    )
    quick: bool = help_field(
        False, "smoke run: tiny demos/model/steps/episodes; the success rate is NOT meaningful"
    )
    preset: Literal["paper", "cpu", "quick"] = help_field("cpu", "training preset (--quick forces quick)")
    variant: Literal["canonical", "placement", "distractor", "camera_jitter"] = help_field(
        "canonical", "task variant to evaluate on"
    )
    demos: int | None = help_field(
        None,
        "demonstrations to collect (default: the preset's num_demos, else 50; the file's split holds out 10 %%)",
    )
    total_steps: int | None = help_field(None, "training steps (default: the preset's)")
    eval_episodes: int | None = help_field(
        None,
        "evaluation episodes on the fixed initial states, shared out over the split's runs (default: the "
        "preset's, 50 for cpu: 25 in each test run)",
    )
    split: Literal["test", "val"] = help_field(
        "test",
        "stored scenes to evaluate on: test (runs 1 and 2) for a number to report, val (run 0) for a choice "
        "(docs/evaluation.md)",
    )
    eval_horizon: int | None = help_field(
        None,
        "policy steps per evaluation episode (default: the task's horizon for the variant; --quick: 20)",
    )
    deterministic: bool = help_field(
        False, "act with the most probable mixture mode instead of sampling (the paper sampled)"
    )
    expert_noise: float = help_field(
        0.05,
        "std of Gaussian noise on the scripted expert's dxyz actions, in action units (wider state coverage)",
    )
    workers: int = help_field(2, "worker processes collecting demonstrations and running evaluation episodes")
    threads: int = help_field(2, "torch threads for proposals, training and evaluation")
    seed: int = help_field(7, "training seed (the paper's 7)")
    rpn_weights: str | None = help_field(
        None, "sim-RPN state dict to propose with (default: the shipped v3 weights, see POLICY_RPN_WEIGHTS)"
    )


def parse_args(
    argv: Sequence[str] | None = None, task: str | None = None, example: str | None = None
) -> Args:
    """The command line of ``Args`` (each field's help is its ``--help`` text). ``task``: a script of one
    task (``examples/bc_<task>.py``), where ``--task`` defaults to it and another task is refused."""
    description = "One task end to end: collect demos, propose, train VIOLA, evaluate on the fixed scenes."
    example = example or f"viola-rl pipeline --task {task or 'kitchen'} --quick"
    parser = dataclass_parser(Args, description, example, prog=None if task else "viola-rl pipeline")
    if task is not None:
        parser.set_defaults(task=task)
    ns = parser.parse_args(argv)
    if task is not None and ns.task != task:
        parser.error(
            f"this script runs {task}; for {ns.task} run examples/bc_{ns.task}.py or viola-rl pipeline"
        )
    return Args(**vars(ns))


def learning_curve_png(steps, losses, ckpt_steps, ckpt_losses, path: Path, title: str) -> Path | None:
    """Training loss against step (smoothed over the raw per-batch loss) with the eval-mode selection loss of
    each checkpoint as points (:func:`viola_rl.plots.learning_curve`); None without matplotlib."""
    checkpoints = plots.Series(ckpt_steps, ckpt_losses, label="eval-mode selection loss (checkpoints)")
    return plots.learning_curve(steps, losses, path, points=checkpoints, title=title, ylabel="loss (NLL)",
                                label="train NLL")  # fmt: skip


def evaluation_horizon(args: Args) -> int | None:
    """``--eval-horizon``, else the task's horizon for the variant; None under ``--quick`` (its preset's)."""
    if args.eval_horizon:
        return int(args.eval_horizon)
    return None if args.quick else task_horizon(args.task, args.variant)


def main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl pipeline``."""
    return run(parse_args(argv))


def run(args: Args) -> int:
    """Collect, propose, train and evaluate ``args.task`` (each stage reuses what an earlier run left)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    task = args.task
    log = logging.getLogger(f"bc_{task}")
    torch.set_num_threads(args.threads)
    out = Path(args.out or f"outputs/bc_{task}") / ("quick" if args.quick else args.preset)
    out.mkdir(parents=True, exist_ok=True)
    horizon = evaluation_horizon(args)
    overrides = {k: v for k, v in {"total_steps": args.total_steps, "eval_horizon": horizon}.items() if v}
    cfg = get_preset("quick" if args.quick else args.preset, task=task, seed=args.seed, **overrides)
    n_demos = args.demos or cfg.num_demos or 50
    n_eval = args.eval_episodes or cfg.eval_episodes
    times: dict[str, float] = {}

    # ---- 1. demonstrations (scripted expert; resumable)
    t0 = time.perf_counter()
    size = cfg.policy_setting("image_size")
    data = out / f"{task}_{size}px_{n_demos}demos_noise{args.expert_noise:g}.hdf5"
    collect_demos(task, n_demos, data, workers=args.workers, image_size=size,
                  noise=args.expert_noise, seed=0)  # fmt: skip
    times["collect_s"] = time.perf_counter() - t0

    # ---- 2. proposals from the shipped sim-pretrained RPN (skips demos that already have them). A dataset
    # proposed by an earlier run keeps the weights it was proposed with (older shipped versions stay in the
    # package), so a model trained on it is evaluated with the boxes it learned from
    t0 = time.perf_counter()
    with h5py.File(data, "r") as f:
        earlier = f["data"].attrs.get("proposal_source")
    earlier = earlier.decode() if isinstance(earlier, bytes) else earlier
    earlier_weights = find_sim_rpn_weights(str(earlier)) if earlier is not None else None
    weights = Path(args.rpn_weights) if args.rpn_weights else (earlier_weights or POLICY_RPN_WEIGHTS)
    k = cfg.policy_setting("num_proposals")
    proposer = pretrained_proposals(size, k, path=weights)  # upsamples frames below 128 px
    propose_dataset(data, proposer, source=sim_rpn_source(weights), k=k, progress=True)
    times["propose_s"] = time.perf_counter() - t0

    # ---- 3. train VIOLA (or load the model a previous run saved)
    t0 = time.perf_counter()
    model_path = out / "model.pt"
    if model_path.exists():
        model = VIOLA.load(model_path)
        log.info("reusing %s", model_path)
    else:
        model = VIOLA(task, data, cfg, log_dir=out / "runs", exp_name="viola")
        model.learn(resume=True)  # continues an interrupted run from runs/viola/checkpoints/last.pt
        model.save(model_path)
    model.proposal_module = ProposalModule(proposer.configure(k=k))
    times["train_s"] = time.perf_counter() - t0
    last = load_weights_only(
        out / "runs/viola/checkpoints/last.pt", "training checkpoint", "re-run the pipeline"
    )
    curve = last["curve"]
    curve_png = learning_curve_png(curve["step"], curve["loss"], curve["ckpt_step"], curve["ckpt_loss"],
                                   out / "learning_curve.png", f"VIOLA {task.capitalize()} ({'quick' if args.quick else args.preset})")  # fmt: skip

    # ---- 4. evaluate on the fixed Canonical initial states (5 zero-motion steps, then the policy), in
    # parallel env workers with batched inference; every finished episode is appended to a JSONL file, so an
    # interrupted evaluation resumes where it stopped
    t0 = time.perf_counter()
    mode = "det" if args.deterministic else "sampled"
    results_path = out / f"eval_{args.variant}_{args.split}_h{cfg.eval_horizon}_{mode}.jsonl"
    if (
        results_path.exists()
        and ResultsFile(results_path).header.get("model_sha256")
        != model_record(model, model_path)["model_sha256"]
    ):
        log.info("%s belongs to an older model; starting it over", results_path)
        results_path.replace(results_path.with_suffix(".stale.jsonl"))
    runs = runs_of(args.split)
    summary_eval = evaluate_parallel(
        model, task, [args.variant], runs=runs, episodes=episodes_per_run(n_eval, args.split), results_path=results_path,
        num_workers=args.workers, horizon=cfg.eval_horizon, deterministic=args.deterministic, seed=args.seed,
        model_path=model_path, video_dir=out / "videos", video_episodes=[0], progress_bar=True,
    )  # fmt: skip
    variant_summary = summary_eval["variants"][args.variant]
    episodes = [r for r in ResultsFile(results_path).episodes if r["variant"] == args.variant]
    result = {
        "success_rate": variant_summary["success_mean"],
        "n_episodes": len(episodes),
        "mean_episode_length": variant_summary["mean_length"],
        "successes": [bool(r["success"]) for r in episodes],
    }
    video = out / "videos" / f"{task}_{args.variant}_run{runs[0]}_ep0.mp4"
    if video.exists():
        shutil.copyfile(video, out / "rollout.mp4")
    times["eval_s"] = time.perf_counter() - t0
    timing = summary_eval["timing"].get(args.variant)
    eval_steps_per_s = None if timing is None else timing["steps_per_s"]

    # ---- 5. report
    summary = {
        "task": task,
        "variant": args.variant,
        "quick": args.quick,
        "note": "quick smoke run: the success rate is not meaningful" if args.quick else "",
        "success_rate": result["success_rate"],
        "n_episodes": result["n_episodes"],
        "mean_episode_length": result["mean_episode_length"],
        "eval_horizon": cfg.eval_horizon,
        "eval_split": args.split,
        "eval_runs": list(runs),
        "best_selection_loss": float(last["best_loss"]),
        "best_step": int(last["best_step"]),
        "train_config": cfg.to_dict(),
        "n_demos": n_demos,
        "model_path": str(model_path),
        "dataset": str(data),
        "times_s": times,
        "torch_threads": args.threads,
        "eval_env_steps_per_s": eval_steps_per_s,
        "eval_results": str(results_path),
    }
    atomic_write_json(out / "results.json", summary)  # examples/online_finetune.py reads it
    tag = " (quick smoke run: not meaningful)" if args.quick else ""
    print(
        f"{task.capitalize()}/{args.variant}: success rate {result['success_rate']:.3f} over {result['n_episodes']} episodes "
        f"({args.split} scenes, runs {', '.join(map(str, runs))}){tag}"
    )
    print(
        f"results: {out / 'results.json'}  curve: {curve_png or f'not drawn ({plots.INSTALL_HINT})'}  "
        f"video: {out / 'rollout.mp4'}"
    )
    print("stage times (s): " + ", ".join(f"{k}={v:.0f}" for k, v in times.items()))
    return 0
