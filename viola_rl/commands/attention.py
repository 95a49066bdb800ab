"""``viola-rl attention``: draw the top-3 regions the action token attends to over one evaluation episode."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from viola_rl.args import add_common, command_parser
from viola_rl.commands.eval import load_agent_for_eval
from viola_rl.evaluation.attention import rollout_attention, write_strip
from viola_rl.evaluation.engine import WARMUP_STEPS
from viola_rl.evaluation.rollout import write_video

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl attention``: PNG strip + MP4 of the top-3 attended regions over one evaluation episode."""
    p = command_parser(
        "viola-rl attention", "Draw the top-3 regions the action token attends to in a rollout."
    )
    p.add_argument(
        "model",
        metavar="MODEL",
        help="model file written by VIOLA.save / viola-rl train (VIOLA or VIOLA-Patch)",
    )
    add_common(
        p, "task", "variant",
        task={"default": None, "help": "task of the episode (default: the one the model records)"},
        variant={"help": "variant of the stored scene"},
    )  # fmt: skip
    p.add_argument("--run", type=int, default=0, help="run of the stored scenes (0: val, 1-2: test)")
    p.add_argument("--episode", type=int, default=0, help="stored scene id within the run")
    p.add_argument("--steps", type=int, default=None, help="policy steps (default: the task's horizon)")
    p.add_argument("--deterministic", action="store_true",
                   help="act with the most probable mode's mean instead of sampling")  # fmt: skip
    p.add_argument("--rpn", default=None, help="proposal RPN weights (default: the ones the model records)")
    p.add_argument("--scale", type=int, default=4, help="integer upscaling of the drawn frames")
    p.add_argument("--strip-frames", type=int, default=8, help="frames in the PNG strip (evenly spaced)")
    add_common(p, "out", "device", out={"default": "results/attention", "help": "folder of the PNG and MP4"})
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    import viola_envs
    from viola_envs import initial_states
    from viola_rl.evaluation.parallel import task_horizon

    agent, task = load_agent_for_eval(args.model, task=args.task, rpn=args.rpn, device=args.device)
    steps = args.steps or task_horizon(task, args.variant)
    env = viola_envs.make_task(
        task, variant=args.variant, image_size=agent.policy_config.image_size, horizon=steps + WARMUP_STEPS
    )
    scenes = initial_states.load(task, args.variant)
    out = rollout_attention(
        agent, env, steps, initial_state=scenes.states[args.run, args.episode],
        episode_index=int(scenes.episode_index[args.run, args.episode]), deterministic=args.deterministic,
        scale=args.scale,
    )  # fmt: skip
    stem = Path(args.out) / f"{task}_{args.variant}_run{args.run}_ep{args.episode}_attention"
    png = write_strip(out["frames"], stem.with_suffix(".png"), args.strip_frames)
    mp4 = write_video(out["frames"], stem.with_suffix(".mp4"))
    print(f"wrote {png} and {mp4} ({len(out['frames'])} steps, success={out['success']})")
    return 0
