"""Online fine-tuning of the VIOLA Sorting policy: IBRL vs filtered BC at equal env steps.

Reads the checkpoint that examples/bc_sorting.py wrote (named in its ``results.json``; a quick one is trained
when there is none),
evaluates on fixed Canonical initial states, fine-tunes, evaluates on the same states again, and writes
``results.json`` and ``success_vs_steps.png`` (drawn with cv2) into ``--out``.

    python examples/online_finetune.py --quick        # smoke run
    python examples/online_finetune.py                # the default budget for a 2-core CPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

import viola_envs
from viola_envs import initial_states
from viola_rl.agents.online import OnlineFinetuner
from viola_rl.agents.viola import VIOLA
from viola_rl.evaluation.rollout import evaluate_policy


@dataclass
class Args:
    bc_results: str = "outputs/bc_sorting/cpu/results.json"
    """results.json of examples/bc_sorting.py: names the model and the demonstrations (with proposals) it
    trained on. Missing: a quick BC policy is trained first (examples/bc_sorting.py --quick)."""
    bc_checkpoint: str = ""
    """VIOLA.save() file (overrides the one named in --bc-results)."""
    dataset: str = ""
    """the demonstrations with obs/proposals (overrides the one named in --bc-results)."""
    out: str = "outputs/online_finetune"
    """Output directory (checkpoints, results.json, success_vs_steps.png)."""
    frames: int = 20_000
    """Env steps of fine-tuning per method (about 20-25 min per method on 2 CPU cores)."""
    eval_episodes: int = 20
    """Episodes on fixed Canonical initial states, before and after."""
    horizon: int = 600
    """Episode length while collecting and evaluating (the cpu-preset BC policy's successes take 260-600)."""
    methods: str = "ibrl,filtered_bc"
    """Comma-separated methods to run from the same BC checkpoint."""
    quick: bool = False
    """Smoke run: 200 frames, 2 eval episodes, horizon 40."""


def parse_args() -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        if f.type == "bool":
            p.add_argument(f"--{f.name.replace('_', '-')}", action="store_true")
        else:
            p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default)
    args = Args(**vars(p.parse_args()))
    if args.quick:
        args.frames, args.eval_episodes, args.horizon = 200, 2, 40
    return args


def draw_curve(curves: dict[str, tuple[list[float], list[float]]], path: Path) -> None:
    """Success rate (moving average over 20 episodes) vs env steps, one colour per method."""
    h, w, m = 360, 560, 50
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.rectangle(img, (m, 20), (w - 20, h - m), (0, 0, 0), 1)
    x_max = max([max(x) for x, _ in curves.values() if x] + [1.0])
    colours = [(200, 60, 20), (20, 120, 220), (40, 160, 40)]
    for i, (name, (x, y)) in enumerate(curves.items()):
        if len(x) < 2:
            continue
        ys = np.convolve(y, np.ones(min(20, len(y))) / min(20, len(y)), mode="valid")
        xs = np.asarray(x[len(x) - len(ys) :])
        pts = np.stack([m + xs / x_max * (w - 20 - m), (h - m) - ys * (h - m - 20)], 1).astype(np.int32)
        cv2.polylines(img, [pts], False, colours[i % 3], 2)
        cv2.putText(img, name, (m + 10, 40 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colours[i % 3], 1)
    cv2.putText(
        img, f"env steps (max {int(x_max)})", (w // 2 - 80, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, 0, 1
    )
    cv2.putText(img, "success", (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, 0, 1)
    cv2.imwrite(str(path), img)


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


def main() -> None:
    args = parse_args()
    logging.basicConfig(level=logging.INFO)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    args.bc_checkpoint, args.dataset = bc_starting_point(args)

    # ---- fixed evaluation scenes and the starting BC policy
    states = initial_states.load("sorting", "canonical").states[0, : args.eval_episodes]
    bc = VIOLA.load(args.bc_checkpoint)
    env = viola_envs.make_task("sorting", variant="canonical", image_size=bc.policy_config.image_size)
    # greedy on both sides of the comparison: the BC policy's most probable mode before, and after fine-tuning
    # IBRL's greedy pick (no exploration noise) / filtered BC's mode
    before = evaluate_policy(bc, env, args.eval_episodes, initial_states=states, horizon=args.horizon,
                             deterministic=True)  # fmt: skip
    results = {"args": dataclasses.asdict(args), "bc_before": before.to_dict(), "methods": {}}

    # ---- fine-tune each method from the same checkpoint, at the same env-step budget
    curves = {}
    for method in args.methods.split(","):
        agent = OnlineFinetuner(VIOLA.load(args.bc_checkpoint), "sorting", args.dataset, method=method,
                                horizon=args.horizon)  # fmt: skip
        agent.learn(args.frames, checkpoint_dir=out / method, checkpoint_every=max(args.frames // 4, 1))
        agent.save(out / method)
        after = evaluate_policy(agent, env, args.eval_episodes, initial_states=states, horizon=args.horizon,
                                deterministic=True)  # fmt: skip
        results["methods"][method] = {"after": after.to_dict(), "frames": agent.frames, "updates": agent.updates,
                                      "train_curve": agent.curve}  # fmt: skip
        curves[method] = (agent.curve["frames"], agent.curve["success"])

    # ---- report
    (out / "results.json").write_text(json.dumps(results, indent=2))
    draw_curve(curves, out / "success_vs_steps.png")
    logging.info(
        "before %.2f | %s",
        before.success_rate,
        ", ".join(f"{k} {v['after']['success_rate']:.2f}" for k, v in results["methods"].items()),
    )


if __name__ == "__main__":
    main()
