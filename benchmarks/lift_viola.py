"""VIOLA on a dataset and env this project did not write: robosuite's own ``Lift`` in robomimic's layout.

Stages (each skipped when its output exists, so an interrupted run resumes):

1. collect: ``--demos`` scripted Lift demos (:class:`viola_envs.foreign.LiftExpert`, OSC_POSE 7-D) at
   ``--image-size`` px with robosuite's ``robosuite.make("Lift", ...)`` -> ``<out>/lift.hdf5`` (or
   ``--reuse-demos`` copies an earlier run's file, and its collect time);
2. propose: the shipped sim RPN's top-K boxes of every agentview frame, on the file's frames (``viola-rl
   propose``);
3. train: the ``--preset`` for ``--steps`` steps (the frames resized to the preset's size, boxes scaled with
   them, K per run), resumable from the run's ``last.pt`` -> ``<out>/model.pt`` (which records the frame size
   the proposals were made on);
4. evaluate: ``--episodes`` fixed seeds (0 ... N-1) in robosuite's Lift through the TorchRL env and the
   resumable evaluator; the env workers propose on the env's own frames, before the resize, as the demos'
   proposals were made -> ``<out>/eval.jsonl``.

    python benchmarks/lift_viola.py --demos 30 --steps 500 --episodes 50 --out outputs/lift_viola

``--until STAGE`` stops after a stage; the same command without it resumes. Writes results/lift_viola.json and
.md (atomically): success over the seeds, seconds per stage (summed over resumed runs), the machine, the commit
and, with ``--notes FILE``, that file's findings.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from viola_rl.atomic import atomic_write_json, atomic_write_text  # noqa: E402

log = logging.getLogger("lift_viola")
REPO = Path(__file__).resolve().parents[1]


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


def _load_note(start: list[float], end: list[float] | None, cores: int) -> str:
    """How far the stage times can be trusted, from the 1-minute load average at the start and the end."""
    loads = [start[0]] + ([end[0]] if end else [])
    said = f"load average {start[0]} at the start, {end[0] if end else '?'} at the end, {cores} cores"
    if max(loads) > cores + 0.5:
        return f"Times are wall-clock ({said}): other jobs shared the CPU, so they are upper bounds."
    return f"Times are wall-clock ({said}): the CPU was not oversubscribed at either end."


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demos", type=int, default=30)
    p.add_argument("--image-size", type=int, default=84, help="collected frame size (robomimic's 84 px)")
    p.add_argument("--preset", default="quick", help="training preset (its network; every demo is used)")
    p.add_argument("--steps", type=int, default=500, help="training steps")
    p.add_argument("--batch-size", type=int, default=8, help="windows per step")
    p.add_argument("--lr", type=float, default=1e-3, help="learning rate")
    p.add_argument("--k", type=int, default=6, help="proposals per frame (K, set per run)")
    p.add_argument(
        "--min-std", type=float, default=None,
        help="the GMM's smallest std (default: the policy's 1e-4); Lift's scripted demos have constant rotation "
        "and +-1 gripper actions, whose NLL then dominates the clipped gradient",
    )  # fmt: skip
    p.add_argument("--episodes", type=int, default=50, help="fixed seeds 0..N-1 to evaluate on")
    p.add_argument("--horizon", type=int, default=60, help="policy steps per evaluation episode")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--proprio-norm", action="store_true",
        help="normalise the arm and gripper inputs by the demos' statistics (the cpu preset does; quick does not)",
    )  # fmt: skip
    p.add_argument(
        "--checkpoint-every", type=int, default=100, help="training steps between selection checks"
    )
    p.add_argument("--snapshot-every", type=int, default=None, help="keep the weights every N steps (probes)")
    p.add_argument(
        "--reuse-demos", default=None,
        help="copy this earlier run's lift.hdf5 instead of collecting (its folder's timing.json gives collect's s)",
    )  # fmt: skip
    p.add_argument(
        "--until", choices=("collect", "propose", "train", "evaluate"), default="evaluate",
        help="stop after this stage (a later run with the same --out resumes)",
    )  # fmt: skip
    p.add_argument("--notes", default=None, help="a Markdown file appended to the results (findings)")
    p.add_argument("--out", default="outputs/lift_viola")
    p.add_argument("--results", default="results/lift_viola")
    args = p.parse_args()
    from viola_rl.hardware import load_average

    load_start = load_average() or [float("nan")]  # beside the end's (machine_info): was the CPU shared?
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data, model_path, results = out / "lift.hdf5", out / "model.pt", out / "eval.jsonl"
    proposed = out / "proposed.done"
    stages = Stages(out)

    from viola_rl.data.episodes import collect_robosuite_demos

    if args.reuse_demos and not data.exists():
        reused = Path(args.reuse_demos)
        shutil.copyfile(reused, out / "lift.hdf5.part")
        os.replace(out / "lift.hdf5.part", data)
        earlier = reused.parent / "timing.json"
        if earlier.exists():  # the collect seconds are those of the run that collected the file
            stages.seconds["collect"] = json.loads(earlier.read_text())["collect"]
        atomic_write_json(stages.path, stages.seconds, indent=2)
        atomic_write_text(out / "demos_from.txt", f"{reused.resolve()}\n")
    stages.run("collect", data.exists(), lambda: collect_robosuite_demos(
        data, args.demos, image_size=args.image_size, seed=0, noise=0.1))  # fmt: skip
    if args.until == "collect":
        return

    def propose() -> None:
        from viola_rl.proposals.dataset import propose_dataset, sim_rpn_source
        from viola_rl.proposals.rpn import pretrained_proposals

        propose_dataset(data, pretrained_proposals(args.image_size, k=args.k), sim_rpn_source(), args.k,
                        progress=False)  # fmt: skip
        proposed.write_text("ok\n")

    stages.run("propose", proposed.exists(), propose)
    if args.until == "propose":
        return

    def train() -> None:
        from viola_rl.agents.viola import VIOLA

        model = VIOLA(None, data, args.preset, log_dir=out / "runs", exp_name="lift", num_proposals=args.k,
                      total_steps=args.steps, batch_size=args.batch_size, lr=args.lr, num_demos=None,
                      lr_schedule="cosine", checkpoint_every=args.checkpoint_every, checkpoint_batches=4,
                      snapshot_every=args.snapshot_every,
                      proprio_norm=args.proprio_norm,
                      **({} if args.min_std is None else {"min_std": args.min_std}))  # fmt: skip
        model.learn(progress_bar=False, resume=True)
        model.save(model_path)

    stages.run("train", model_path.exists(), train)
    if args.until == "train":
        return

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
    write_results(args, agent, summary, stages.seconds, data, load_start)


def _demo_counts(data: Path) -> tuple[list[int], int]:
    """(steps of every demo, number of held-out demos in mask/valid)."""
    import h5py

    with h5py.File(data, "r") as f:
        lengths = [int(f["data"][k].attrs["num_samples"]) for k in f["data"] if k.startswith("demo_")]
        valid = len(f["mask/valid"]) if "mask" in f and "valid" in f["mask"] else 0
    return lengths, valid


def _command(args) -> str:  # noqa: ANN001
    cmd = (
        f"python benchmarks/lift_viola.py --demos {args.demos} --preset {args.preset} --steps {args.steps} "
        f"--batch-size {args.batch_size} --lr {args.lr} --k {args.k} --episodes {args.episodes} "
        f"--horizon {args.horizon} --checkpoint-every {args.checkpoint_every} --out {args.out}"
    )
    if args.proprio_norm:
        cmd += " --proprio-norm"
    for flag, value in (("--min-std", args.min_std), ("--reuse-demos", args.reuse_demos),
                        ("--snapshot-every", args.snapshot_every), ("--notes", args.notes)):  # fmt: skip
        if value is not None:
            cmd += f" {flag} {value}"
    return cmd


def write_results(  # noqa: ANN001
    args, agent, summary: dict, seconds: dict, data: Path, load_start: list[float]
) -> None:
    from viola_rl.hardware import git_label, machine_info, machine_line

    s = summary["variants"]["seeds"]
    n = sum(s["episodes_per_run"].values())
    lengths, valid = _demo_counts(data)
    out = Path(args.out)
    reused = (out / "demos_from.txt").read_text().strip() if (out / "demos_from.txt").exists() else None
    episodes = [
        json.loads(line) for line in (out / "eval.jsonl").read_text().splitlines() if '"episode"' in line
    ]
    won = sorted(e["episode"] for e in episodes if e.get("type") == "episode" and e.get("success"))
    cfg = agent.policy_config
    record = {
        "env": "robosuite Lift (robosuite.make), Panda, OSC_POSE 7-D",
        "demos": len(lengths),
        "heldout_demos": valid,
        "demo_steps": sum(lengths),
        "demos_reused_from": reused,
        "collected_image_size": args.image_size,
        "policy_image_size": cfg.image_size,
        "proposal_image_size": agent.proposal_image_size,
        "num_proposals": cfg.num_proposals,
        "history": cfg.history,
        "min_std": cfg.min_std,
        "proprio_norm": cfg.proprio_norm,
        "preset": args.preset,
        "train_steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "episodes": n,
        "horizon": args.horizon,
        "success_rate": s["success_mean"],
        "successful_seeds": won,
        "mean_length": s["mean_length"],
        "seconds": {k: round(v, 1) for k, v in seconds.items()},
        "commit": git_label(),
        "machine": machine_info(),
        "load_average_start": load_start,
        "command": _command(args),
    }
    atomic_write_json(f"{args.results}.json", record, indent=2, sort_keys=True)
    m = record["machine"]
    collect_note = (
        f" The demos were collected by an earlier run of this script ({reused}); its collect time is shown."
        if reused
        else ""
    )
    lines = [
        "# VIOLA on robosuite's own Lift (a foreign env and layout)",
        "",
        f"`{record['command']}` (commit {record['commit']}; {machine_line(m)}).",
        "",
        f"- Data: {record['demos']} scripted demos ({record['demo_steps']} steps; {valid} of them held out for"
        f' checkpoint selection) of `robosuite.make("Lift")` with OSC_POSE (7-D actions), {args.image_size} px'
        " agentview + eye-in-hand, robomimic layout.",
        f"- Policy: VIOLA, `{args.preset}` preset ({cfg.image_size} px: the {args.image_size} px frames resized),"
        f" K = {cfg.num_proposals} sim-RPN proposals made on the {agent.proposal_image_size} px frames (training"
        " and acting alike: the eval workers propose on the env's own frames before the resize), history"
        f" {cfg.history}, {args.steps} training steps of batch {args.batch_size}, lr {args.lr} (cosine).",
        f"- Evaluation: {n} fixed seeds (0-{n - 1}), {args.horizon} policy steps after a 5-step warm-up, in"
        " robosuite's Lift through the TorchRL env and the resumable evaluator; actions sampled from the GMM"
        " (the paper's protocol).",
        "",
        "| success | mean episode length | " + " | ".join(f"{k} (s)" for k in record["seconds"]) + " |",
        "|---|---|" + "---|" * len(record["seconds"]),
        f"| {100 * record['success_rate']:.0f} % ({len(won)}/{n}) | "
        f"{record['mean_length']:.1f} | " + " | ".join(f"{v:.0f}" for v in record["seconds"].values()) + " |",
        "",
        f"Successful seeds: {won}.",
        "",
        _load_note(load_start, m.get("load_average"), m.get("cpu_count") or os.cpu_count() or 1)
        + f" Collect and propose include the robosuite env builds.{collect_note}",
    ]
    if args.notes:
        lines += ["", Path(args.notes).read_text().strip()]
    atomic_write_text(f"{args.results}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
