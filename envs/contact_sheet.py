"""Contact sheet of every task and variant at reset: agentview (with its ground-truth object boxes drawn)
next to the eye-in-hand view, one row per task, one column per variant.

::

    viola-rl scenes                                          # -> results/scenes.png
    viola-rl scenes --out /tmp/s.png --tasks sorting --image-size 96

Each scene is episode 0 of run 0 of the fixed evaluation set (the seed of
:func:`viola_envs.initial_states.episode_seed`), so the sheet shows what evaluation starts from.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from viola_envs.core import TASKS, VARIANTS, make_task
from viola_envs.initial_states import episode_seed

logger = logging.getLogger(__name__)

__all__ = ["draw_boxes", "main", "render_scene", "make_sheet"]

_COLOURS = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
            (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]  # fmt: skip
_LABEL_H = 22


def draw_boxes(
    image: np.ndarray,
    boxes: np.ndarray,
    valid: np.ndarray,
    scale: int = 1,
    names: Sequence[str] | None = None,
) -> np.ndarray:
    """Upscales an RGB ``image`` by ``scale`` and draws the valid XYXY pixel ``boxes``, labelled with
    ``names[i]`` (or the slot index ``i``)."""
    out = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    out = np.ascontiguousarray(out)
    for i, (box, ok) in enumerate(zip(boxes, valid)):
        if not ok:
            continue
        x0, y0, x1, y1 = (np.asarray(box, dtype=np.float64) * scale).round().astype(int)
        colour = _COLOURS[i % len(_COLOURS)]
        cv2.rectangle(out, (x0, y0), (x1, y1), colour, 1)
        label = names[i] if names is not None and i < len(names) else str(i)
        cv2.putText(out, label, (x0 + 2, y0 + 10), cv2.FONT_HERSHEY_PLAIN, 0.7, colour, 1, cv2.LINE_AA)
    return out


def _label(width: int, text: str) -> np.ndarray:
    strip = np.full((_LABEL_H, width, 3), 255, dtype=np.uint8)
    cv2.putText(strip, text, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def render_scene(task: str, variant: str, image_size: int = 128, scale: int = 1) -> np.ndarray:
    """One labelled cell: agentview with boxes | eye-in-hand, at reset of evaluation scene (run 0, ep 0)."""
    env = make_task(task, variant=variant, image_size=image_size, camera_obs=True, gt_boxes=True)
    try:
        obs = env.reset(seed=episode_seed(task, variant, 0, 0), episode_index=0)
        # slot names of the ground-truth boxes live on the robosuite env that TaskEnv owns
        names = getattr(env.env, "box_instance_names", None)
    finally:
        env.close()
    agent = draw_boxes(obs["agentview_image"], obs["gt_boxes"], obs["gt_boxes_valid"], scale, names)
    hand = cv2.resize(
        obs["robot0_eye_in_hand_image"], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST
    )
    gap = np.full((agent.shape[0], 4, 3), 255, dtype=np.uint8)
    images = np.concatenate([agent, gap, hand], axis=1)
    n_boxes = int(np.asarray(obs["gt_boxes_valid"]).sum())
    return np.concatenate([_label(images.shape[1], f"{task} / {variant}  ({n_boxes} boxes)"), images], axis=0)


def make_sheet(
    tasks: Sequence[str], variants: Sequence[str], image_size: int = 128, scale: int = 1
) -> np.ndarray:
    """The RGB contact sheet: rows = tasks, columns = variants."""
    rows = []
    for task in tasks:
        cells = [render_scene(task, variant, image_size, scale) for variant in variants]
        pad = np.full((cells[0].shape[0], 8, 3), 255, dtype=np.uint8)
        row = [c for cell in cells for c in (cell, pad)][:-1]
        rows.append(np.concatenate(row, axis=1))
    pad = np.full((8, rows[0].shape[1], 3), 255, dtype=np.uint8)
    return np.concatenate([r for row in rows for r in (row, pad)][:-1], axis=0)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"could not encode the contact sheet as PNG for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".png.tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(data.tobytes())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="viola-rl scenes",
        description=__doc__.split("\n\n")[0].replace("\n", " "),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--out", default="results/scenes.png", help="PNG file to write")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS), metavar="TASK",
                        help="tasks, one row each")  # fmt: skip
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS),
                        metavar="VARIANT", help="variants, one column each")  # fmt: skip
    parser.add_argument("--image-size", type=int, default=128, help="side in pixels of each camera image")
    parser.add_argument("--scale", type=int, default=2, help="integer upscaling of each image")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    sheet = make_sheet(args.tasks, args.variants, args.image_size, args.scale)
    _write_png(Path(args.out), sheet)
    logger.info("wrote %s (%dx%d)", args.out, sheet.shape[1], sheet.shape[0])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
