"""``viola-rl eval-env``: evaluate a saved policy in the env its dataset names (any robosuite env), resumable."""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Sequence
from pathlib import Path

from viola_rl.args import add_common, command_parser
from viola_rl.commands.eval import parse_ints
from viola_rl.evaluation.results import summary_line

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = command_parser(
        "viola-rl eval-env",
        "Evaluate a saved policy in the robosuite env its dataset's env_args name (parallel, resumable).",
        "viola-rl eval-env runs/lift.pt --seeds 0-49 --workers 2",
    )
    p.add_argument(
        "model",
        metavar="MODEL",
        help="model file written by viola-rl train or an agent's save() (VIOLA, VIOLAPatch, BC, BCRNN)",
    )
    scenes = p.add_mutually_exclusive_group()
    scenes.add_argument("--seeds", default=None, help="fixed scene seeds, e.g. 0-49 (default: 0-49)")
    add_common(
        scenes, "dataset",
        dataset={"help": "start from the first state of each demo of this robomimic-layout file instead"},
    )  # fmt: skip
    p.add_argument("--env-args", default=None,
                   help="JSON env_args (robomimic env_meta) overriding the ones the model records")  # fmt: skip
    p.add_argument(
        "--horizon", type=int, default=None, help="policy steps (default: the preset's eval_horizon)"
    )
    p.add_argument("--deterministic", action="store_true", help="act with the most probable mode's mean")
    add_common(p, "workers", "seed", "device", seed={"help": "seed of the action sampling"})
    p.add_argument("--inference-threads", type=int, default=None, help="torch threads for the policy")
    p.add_argument(
        "--results", default=None, help="JSONL results file (default: results/eval/<model>_<env>.jsonl)"
    )
    add_common(p, "progress")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl eval-env``: play the scenes, print the success rate."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    seeds = parse_ints(args.seeds or "0-49")
    from viola_rl.agents.imitation import ImitationAgent
    from viola_rl.evaluation.dataset_env import dataset_scenes, evaluate_in_dataset_env, seed_scenes

    agent = ImitationAgent.load(args.model, device=args.device)
    env_args = json.loads(args.env_args) if args.env_args else agent.env_args
    if not env_args or (env_args.get("env_kwargs") or {}).get("task"):
        raise ValueError(
            f"{args.model} records no robosuite env_args (it was trained on one of the project's tasks: use "
            "`viola-rl eval`), or pass --env-args"
        )
    if args.dataset:
        scenes, kind = dataset_scenes(args.dataset), "dataset_states"
    else:
        scenes, kind = seed_scenes(env_args, seeds), "seeds"
    name = env_args["env_name"]
    results = args.results or f"results/eval/{Path(args.model).stem}_{name}.jsonl"
    summary = evaluate_in_dataset_env(
        agent, env_args, scenes, results_path=results, scene_kind=kind, num_workers=args.workers,
        horizon=args.horizon, deterministic=args.deterministic, seed=args.seed, model_path=args.model,
        inference_threads=args.inference_threads, progress_bar=not args.no_progress,
    )  # fmt: skip
    print(f"{summary.get('method', '?')} in {name} ({results}): {summary_line(summary['variants'][kind])}")
    return 0
