"""``viola-rl teleop`` (human demos through robosuite's input devices) and ``viola-rl playback`` (demo -> MP4)."""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Sequence

from viola_rl.args import add_common, command_parser

__all__ = ["main", "playback_main"]


def _parser() -> argparse.ArgumentParser:
    p = command_parser(
        "viola-rl teleop",
        "Drive a task with a keyboard or SpaceMouse; successful episodes go into a robomimic HDF5 (appended, "
        "resumable, each demo marked source=human:<device>).",
        "viola-rl teleop Lift data/lift.hdf5 --device keyboard --demos 5",
    )
    p.add_argument(
        "task", metavar="TASK", help="a project task (sorting, stacking, kitchen) or a robosuite env"
    )
    p.add_argument("path", metavar="PATH", help="HDF5 file to add demos to (created if absent)")
    p.add_argument("--device", default="keyboard", choices=["keyboard", "spacemouse"], help="input device")
    p.add_argument("--demos", type=int, default=1, help="successful demos to keep")
    p.add_argument("--image-size", type=int, default=84, help="camera size for a new file")
    p.add_argument("--controller", default="OSC_POSE", choices=["OSC_POSE", "OSC_POSITION"],
                   help="controller for a new file (an existing file's own is used)")  # fmt: skip
    p.add_argument("--pos-sensitivity", type=float, default=1.0, help="device position gain")
    p.add_argument("--rot-sensitivity", type=float, default=1.0, help="device rotation gain")
    p.add_argument("--max-fps", type=float, default=20.0, help="control steps per second at most")
    p.add_argument(
        "--view", action="store_true", help="show the agentview camera in a window (needs a display)"
    )
    return p


def _viewer():  # noqa: ANN202
    import cv2

    def show(obs) -> None:  # noqa: ANN001
        frame = obs.get("agentview_image")
        if frame is not None:
            cv2.imshow("viola-rl teleop", cv2.cvtColor(cv2.resize(frame, (384, 384)), cv2.COLOR_RGB2BGR))
            cv2.waitKey(1)

    return show


def main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl teleop TASK PATH --device keyboard|spacemouse``."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from viola_rl.teleop import DeviceActor, make_device, make_task_for, teleoperate

    if args.view and not os.environ.get("DISPLAY"):
        raise ValueError("--view needs a display (DISPLAY is not set)")
    task = make_task_for(args.task, args.path, image_size=args.image_size, controller=args.controller)
    try:
        device = make_device(args.device, task.env, pos_sensitivity=args.pos_sensitivity,
                             rot_sensitivity=args.rot_sensitivity)  # fmt: skip
        out = teleoperate(
            task, args.path, DeviceActor(device, task.action_dim), demos=args.demos,
            source=f"human:{args.device}", max_fps=args.max_fps, on_frame=_viewer() if args.view else None,
        )  # fmt: skip
    finally:
        task.close()
    print(f"{args.path}: {out['added']} demos added ({out['episodes']} episodes played)")
    return 0


def playback_main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl playback PATH --demo demo_0 --out demo_0.mp4``."""
    p = command_parser("viola-rl playback", "Render a demo's stored camera frames to MP4 (side by side).")
    add_common(p, "dataset", "out", dataset={"required": True}, out={"default": None,
               "help": "MP4 path (default: <dataset>_<demo>.mp4)"})  # fmt: skip
    p.add_argument("--demo", default="demo_0", help="demo name")
    p.add_argument("--cameras", nargs="+", default=None, help="image keys (default: every camera)")
    p.add_argument("--fps", type=int, default=20, help="frames per second")
    args = p.parse_args(argv)
    from viola_rl.teleop import playback

    out = args.out or f"{os.path.splitext(args.dataset)[0]}_{args.demo}.mp4"
    print(playback(args.dataset, args.demo, out, cameras=args.cameras, fps=args.fps))
    return 0
