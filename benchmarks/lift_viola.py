"""VIOLA on a dataset and env this project did not write: robosuite's own ``Lift`` in robomimic's layout.

Stages (each skipped when its output exists, so an interrupted run resumes):

1. collect: ``--demos`` scripted Lift demos (:class:`viola_envs.foreign.LiftExpert`, OSC_POSE 7-D) at
   ``--image-size`` px with robosuite's ``robosuite.make("Lift", ...)`` -> ``outputs/lift_viola/lift.hdf5``;
2. propose: the shipped sim RPN's top-K boxes of every agentview frame (``viola-rl propose``);
3. train: the ``--preset`` for ``--steps`` steps (84 px frames resized to the preset's size, K per run),
   resumable from the run's ``last.pt`` -> ``outputs/lift_viola/model.pt``;
4. evaluate: ``--episodes`` fixed seeds (0 ... N-1) in robosuite's Lift through the TorchRL env and the
   resumable evaluator -> ``outputs/lift_viola/eval.jsonl``.

    nice -n 5 python benchmarks/lift_viola.py --demos 30 --steps 500 --episodes 50

Writes results/lift_viola.json and .md (atomically): success over the seeds, seconds per stage (summed over
resumed runs), the machine, and the commit.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from viola_rl.atomic import atomic_write_json, atomic_write_text  # noqa: E402

log = logging.getLogger("lift_viola")
REPO = Path(__file__).resolve().parents[1]


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


class Stages:
    """Seconds per stage, kept in ``<out>/timing.json`` so resumed runs add up."""

    def __init__(self, out: Path) -> None:
        self.path = out / "timing.json"
        self.seconds: dict[str, float] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def run(self, name: str, done: bool, fn) -> None:  # noqa: ANN001
        if done:
            log.info("%s: output exists, skipped", name)
            return
        t0 = time.perf_counter()
        try:
            fn()
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
            atomic_write_json(self.path, self.seconds, indent=2)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demos", type=int, default=30)
    p.add_argument("--image-size", type=int, default=84, help="collected frame size (robomimic's 84 px)")
    p.add_argument("--preset", default="quick", help="training preset (its network; every demo is used)")
    p.add_argument("--steps", type=int, default=500, help="training steps")
    p.add_argument("--batch-size", type=int, default=8, help="windows per step")
    p.add_argument("--lr", type=float, default=1e-3, help="learning rate")
    p.add_argument("--k", type=int, default=6, help="proposals per frame (K, set per run)")
    p.add_argument("--episodes", type=int, default=50, help="fixed seeds 0..N-1 to evaluate on")
    p.add_argument("--horizon", type=int, default=60, help="policy steps per evaluation episode")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="outputs/lift_viola")
    p.add_argument("--results", default="results/lift_viola")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data, model_path, results = out / "lift.hdf5", out / "model.pt", out / "eval.jsonl"
    proposed = out / "proposed.done"
    stages = Stages(out)

    from viola_rl.data.episodes import collect_robosuite_demos

    stages.run("collect", data.exists(), lambda: collect_robosuite_demos(
        data, args.demos, image_size=args.image_size, seed=0, noise=0.1))  # fmt: skip

    def propose() -> None:
        from viola_rl.proposals.dataset import propose_dataset, sim_rpn_source
        from viola_rl.proposals.rpn import pretrained_proposals

        propose_dataset(data, pretrained_proposals(args.image_size, k=args.k), sim_rpn_source(), args.k,
                        progress=False)  # fmt: skip
        proposed.write_text("ok\n")

    stages.run("propose", proposed.exists(), propose)

    def train() -> None:
        from viola_rl.agents.viola import VIOLA

        model = VIOLA(None, data, args.preset, log_dir=out / "runs", exp_name="lift", num_proposals=args.k,
                      total_steps=args.steps, batch_size=args.batch_size, lr=args.lr, num_demos=None,
                      lr_schedule="cosine", checkpoint_every=100, checkpoint_batches=4)  # fmt: skip
        model.learn(progress_bar=False, resume=True)
        model.save(model_path)

    stages.run("train", model_path.exists(), train)

    from viola_rl.agents.viola import VIOLA
    from viola_rl.evaluation.dataset_env import evaluate_in_dataset_env, seed_scenes

    agent = VIOLA.load(model_path)
    summary: dict = {}

    def evaluate() -> None:
        scenes = seed_scenes(agent.env_args, range(args.episodes))
        summary.update(evaluate_in_dataset_env(
            agent, agent.env_args, scenes, results_path=results, num_workers=args.workers,
            horizon=args.horizon, model_path=model_path, inference_threads=args.threads,
        ))  # fmt: skip

    played = results.read_text().count('"type": "episode"') if results.exists() else 0
    if played >= args.episodes:  # nothing left to play: read the summary without counting its seconds
        evaluate()
    else:
        stages.run("evaluate", False, evaluate)
    write_results(args, agent, summary, stages.seconds, data)


def write_results(args, agent, summary: dict, seconds: dict, data: Path) -> None:  # noqa: ANN001
    import h5py

    from viola_rl.hardware import machine_info, machine_line

    s = summary["variants"]["seeds"]
    n = sum(s["episodes_per_run"].values())
    with h5py.File(data, "r") as f:
        lengths = [int(f["data"][k].attrs["num_samples"]) for k in f["data"] if k.startswith("demo_")]
    cfg = agent.policy_config
    record = {
        "env": "robosuite Lift (robosuite.make), Panda, OSC_POSE 7-D",
        "demos": len(lengths),
        "demo_steps": sum(lengths),
        "collected_image_size": args.image_size,
        "policy_image_size": cfg.image_size,
        "num_proposals": cfg.num_proposals,
        "history": cfg.history,
        "preset": args.preset,
        "train_steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "episodes": n,
        "horizon": args.horizon,
        "success_rate": s["success_mean"],
        "mean_length": s["mean_length"],
        "seconds": {k: round(v, 1) for k, v in seconds.items()},
        "commit": _commit(),
        "machine": machine_info(),
        "command": (
            f"python benchmarks/lift_viola.py --demos {args.demos} --preset {args.preset} --steps {args.steps} "
            f"--batch-size {args.batch_size} --lr {args.lr} --k {args.k} --episodes {args.episodes} "
            f"--horizon {args.horizon}"
        ),  # fmt: skip
    }
    atomic_write_json(f"{args.results}.json", record, indent=2, sort_keys=True)
    m = record["machine"]
    lines = [
        "# VIOLA on robosuite's own Lift (a foreign env and layout)",
        "",
        f"`{record['command']}` (commit {record['commit']}; {machine_line(m)}; shared with other jobs).",
        "",
        f'- Data: {record["demos"]} scripted demos ({record["demo_steps"]} steps) of `robosuite.make("Lift")`'
        f" with OSC_POSE (7-D actions), {args.image_size} px agentview + eye-in-hand, robomimic layout.",
        f"- Policy: VIOLA, `{args.preset}` preset ({cfg.image_size} px: the {args.image_size} px frames resized),"
        f" K = {cfg.num_proposals} sim-RPN proposals, history {cfg.history}, {args.steps} training steps of"
        f" batch {args.batch_size}, lr {args.lr} (cosine), every demo.",
        f"- Evaluation: {n} fixed seeds (0-{n - 1}), {args.horizon} policy steps after a 5-step warm-up, in"
        " robosuite's Lift through the TorchRL env and the resumable evaluator.",
        "",
        "| success | mean episode length | " + " | ".join(f"{k} (s)" for k in record["seconds"]) + " |",
        "|---|---|" + "---|" * len(record["seconds"]),
        f"| {100 * record['success_rate']:.0f} % ({round(record['success_rate'] * n)}/{n}) | "
        f"{record['mean_length']:.1f} | " + " | ".join(f"{v:.0f}" for v in record["seconds"].values()) + " |",
        "",
        "Lift is easy; the point is that a dataset and env this project did not write work end to end. The",
        f"training budget ({args.steps} steps of batch {args.batch_size}, the `{args.preset}` preset's small"
        " network) was sized to fit the time left on a CPU shared with other jobs (load average"
        f" {m.get('load_average', '?')} at the end): the success rate measures that budget, not what VIOLA can"
        " reach on Lift. Times are wall-clock under that load (upper bounds); collect and propose include the"
        " robosuite env builds. Evaluation samples the GMM (the paper's protocol).",
    ]
    atomic_write_text(f"{args.results}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
