"""``viola-rl eval``: parallel, resumable evaluation of a saved policy on the fixed scenes of a split."""

from __future__ import annotations

import argparse
import functools
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from viola_rl.agents.imitation import ImitationAgent
from viola_rl.args import add_common, command_parser
from viola_rl.distributed_ray import add_ray_argument, check_ray
from viola_rl.evaluation.parallel import evaluate_parallel
from viola_rl.evaluation.results import subgoal_line, summary_line
from viola_rl.evaluation.splits import SPLITS, runs_for

__all__ = ["main", "load_agent_for_eval", "parse_ints"]


def load_agent_for_eval(
    model: str | Path, *, task: str | None = None, rpn: str | Path | None = None, device: str | None = None
) -> tuple[Any, str]:
    """A saved :class:`~viola_rl.VIOLA` and the task to evaluate it on (``task`` overrides the recorded one);
    ``rpn`` replaces its proposal source by other sim-RPN weights (frames upsampled as the shipped ones)."""
    agent = ImitationAgent.load(model, device=device)
    task = task or agent.task
    if task is None:
        raise SystemExit(f"{model} does not record its task; pass --task")
    if rpn is not None and agent.uses_proposals:  # only a VIOLA policy reads proposals
        from viola_rl.proposals.rpn import rpn_proposal_module

        cfg = agent.policy_config
        agent.proposal_module = rpn_proposal_module(rpn, cfg.image_size, cfg.num_proposals, agent.device)
    return agent, task


def _agent_on_gpu(model: str | Path, task: str, rpn: str | Path | None) -> Any:
    """The agent of ``model`` on this process's GPU (what a Ray actor with a GPU fraction acts with)."""
    return load_agent_for_eval(model, task=task, rpn=rpn, device="cuda")[0]


def parse_ints(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def _parser() -> argparse.ArgumentParser:
    p = command_parser(
        "viola-rl eval",
        "Evaluate a saved policy on the fixed initial states in parallel workers (resumable).",
    )
    p.add_argument(
        "model",
        metavar="MODEL",
        help="model file written by viola-rl train or an agent's save() (VIOLA, VIOLAPatch, BC, BCRNN)",
    )
    add_common(
        p, "task", task={"default": None, "help": "task to evaluate on (default: the one the model records)"}
    )
    p.add_argument("--variants", nargs="+", default=["canonical"], metavar="VARIANT",
                   help="variants to evaluate (space or comma separated), or 'all'")  # fmt: skip
    p.add_argument(
        "--split", choices=sorted(SPLITS), default=None,
        help="scenes of a split: val (run 0, for choices) or test (runs 1,2, for reported numbers); "
        "see docs/evaluation.md. Default: val",
    )  # fmt: skip
    p.add_argument(
        "--runs", default=None, help="runs of stored scenes, e.g. 1,2 or 0-2 (within --split if given)"
    )
    p.add_argument("--episodes", type=int, default=100, help="first N scenes of each run")
    p.add_argument(
        "--episode-ids", default=None, help="explicit scene ids instead of --episodes, e.g. 0-9,20"
    )
    add_common(p, "workers", workers={"help": "environment worker processes"})
    p.add_argument(
        "--inference-threads", type=int, default=None,
        help="torch threads for the policy (default: all cores; lower it beside other jobs)",
    )  # fmt: skip
    p.add_argument(
        "--horizon", type=int, default=None,
        help="policy steps (default: the task's horizon per variant, docs/tasks.md)",
    )  # fmt: skip
    p.add_argument("--deterministic", action="store_true",
                   help="act with the most probable mode's mean (the paper sampled)")  # fmt: skip
    add_common(p, "seed", "device", seed={"help": "seed of the action sampling"})
    p.add_argument("--rpn", default=None, help="proposal RPN weights (default: the ones the model records)")
    p.add_argument("--method", default=None, help="method name in tables (default: from the model)")
    p.add_argument(
        "--results", default=None, help="JSONL results file (default: results/eval/<model>_<task>.jsonl)"
    )
    p.add_argument("--video-dir", default=None, help="write MP4s of --video-episodes here")
    p.add_argument("--video-episodes", default="0", help="scene ids to film (with --video-dir), e.g. 0,3-5")
    add_ray_argument(p, "play on --workers Ray actors of the cluster at ADDRESS (alone: a local cluster)")
    p.add_argument(
        "--ray-gpus", type=float, default=0.0,
        help="GPU fraction per Ray actor; each actor then loads MODEL itself onto its GPU (the path must be "
        "readable on every node)",
    )  # fmt: skip
    add_common(p, "progress")
    return p


def _variants(values: Sequence[str]) -> list[str]:
    """``--variants`` as given (``a b``, ``a,b`` or ``all``) -> variant names."""
    from viola_envs.core import VARIANTS

    names = [name for value in values for name in value.split(",") if name]
    if "all" in names:
        return list(VARIANTS)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant(s) {', '.join(unknown)}; valid: {', '.join(VARIANTS)}, all")
    return names


def main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl eval``: parallel, resumable evaluation; prints the summary table."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:  # bad arguments are refused before the model loads
        runs = runs_for(args.split, parse_ints(args.runs) if args.runs else None)
        variants = _variants(args.variants)
    except ValueError as e:
        raise SystemExit(f"viola-rl eval: {e}") from None
    check_ray(args.ray, "viola-rl eval")
    agent, task = load_agent_for_eval(args.model, task=args.task, rpn=args.rpn, device=args.device)
    # with GPUs each actor loads its own copy onto its GPU (a pickled copy keeps this process's device)
    ray_agent = functools.partial(_agent_on_gpu, args.model, task, args.rpn) if args.ray_gpus > 0 else None
    results = args.results or f"results/eval/{Path(args.model).stem}_{task}.jsonl"
    summary = evaluate_parallel(
        agent, task, variants, runs, parse_ints(args.episode_ids) if args.episode_ids else args.episodes,
        results_path=results, num_workers=args.workers, horizon=args.horizon, deterministic=args.deterministic,
        seed=args.seed, model_path=args.model, method=args.method, video_dir=args.video_dir,
        video_episodes=parse_ints(args.video_episodes), progress_bar=not args.no_progress,
        inference_threads=args.inference_threads, ray=args.ray, ray_gpus=args.ray_gpus,
        ray_agent=ray_agent,
    )  # fmt: skip
    print(f"{summary.get('method', '?')} on {task} ({results}):")
    for variant, s in summary["variants"].items():
        print(f"  {variant:<14} {summary_line(s)}")
        if subgoal_line(s):
            print(f"  {'':<14} {subgoal_line(s)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
