"""Recall of the top-K proposals at IoU 0.5 against ground-truth boxes (``viola-rl rpn recall``).

A ground-truth box counts as recalled at K when at least one of the K highest-scoring proposals overlaps it
with IoU >= 0.5; recall = recalled / all ground-truth boxes, pooled over frames (the paper's measure, robot
included). Also reported: recall over the "admissible" ground truth only (area inside the proposal filter's
(16, H*W/4) px^2 range), since boxes outside it can never be proposed.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torchvision.ops import box_iou

from viola_rl.args import COMMON, add_common, command_parser
from viola_rl.atomic import atomic_path, atomic_write_image, atomic_write_text
from viola_rl.proposals.base import MAX_AREA_FRACTION, MIN_AREA

logger = logging.getLogger(__name__)

KS = (5, 10, 15, 20, 25, 30, 35, 40)
PAPER = {  # recall (%) at K = 5..40 reported by the paper
    "sorting": (59, 69, 72, 74, 75, 76, 77, 77),
    "stacking": (67, 74, 77, 79, 80, 81, 82, 83),
    "kitchen": (72, 81, 83, 84, 85, 86, 86, 87),
}


def recall_counts(
    proposals: torch.Tensor, gt_boxes: torch.Tensor, gt_valid: torch.Tensor, ks=KS, iou: float = 0.5
) -> tuple[np.ndarray, int]:
    """Recalled ground-truth counts per K and the number of ground-truth boxes.

    ``proposals`` (N, P, 4) sorted by decreasing score (as the proposal models return them), ``gt_boxes``
    (N, M, 4), ``gt_valid`` (N, M) bool; all XYXY pixels.
    """
    hits = np.zeros(len(ks), dtype=np.int64)
    total = 0
    for props, gts, valid in zip(proposals, gt_boxes, gt_valid):
        gts = gts[valid.bool()].float()
        total += gts.shape[0]
        if gts.shape[0] == 0:
            continue
        ious = box_iou(gts, props.float())  # (M, P)
        for j, k in enumerate(ks):
            hits[j] += int((ious[:, :k] >= iou).any(dim=1).sum())
    return hits, total


def recall_by_slot(
    proposals: torch.Tensor, gt_boxes: torch.Tensor, gt_valid: torch.Tensor, k: int = 20, iou: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Per ground-truth slot (the env's box instances: an object, a robot link, ...): how often it was recalled
    by the top ``k`` proposals, and how often it was visible; both (M,) over the frames."""
    m = gt_boxes.shape[1]
    hits, seen = np.zeros(m, dtype=np.int64), np.zeros(m, dtype=np.int64)
    for props, gts, valid in zip(proposals, gt_boxes, gt_valid):
        idx = torch.nonzero(valid.bool()).flatten()
        if idx.numel() == 0:
            continue
        found = (box_iou(gts[idx].float(), props[:k].float()) >= iou).any(dim=1)
        seen[idx.numpy()] += 1
        hits[idx.numpy()] += found.numpy().astype(np.int64)
    return hits, seen


def instance_names(task: str, variant: str) -> list[str]:
    """Names of a task's ground-truth box slots (index i of ``render_gt_boxes``; a variant's objects are fixed,
    only their poses change between episodes)."""
    import viola_envs

    env = viola_envs.make_task(task, variant, gt_boxes=False, camera_obs=False)
    try:
        return env.env.box_instance_names
    finally:
        env.close()


def admissible(gt_boxes: torch.Tensor, gt_valid: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """``gt_valid`` restricted to boxes whose area the proposal filter keeps (16 < area < H*W/4)."""
    h, w = image_size
    area = (gt_boxes[..., 2] - gt_boxes[..., 0]) * (gt_boxes[..., 3] - gt_boxes[..., 1])
    return gt_valid.bool() & (area > MIN_AREA) & (area < MAX_AREA_FRACTION * h * w)


def recall_at_k(proposals, gt_boxes, gt_valid, ks=KS, iou: float = 0.5) -> dict[int, float]:
    """{K: recall in [0, 1]} (NaN when there is no ground truth)."""
    hits, total = recall_counts(proposals, gt_boxes, gt_valid, ks, iou)
    return {k: (float(h) / total if total else float("nan")) for k, h in zip(ks, hits)}


def collect_frames(
    task: str, variant: str, episodes: int, steps: int, every: int, seed: int, image_size: int
):
    """Fresh frames of a task (noisy scripted expert, reset seeds from ``seed``): images (N, 3, H, W) + GT boxes."""
    import viola_envs
    from viola_envs.experts import make_expert

    # simulate without rendering; render images and ground truth only for the kept frames
    env = viola_envs.make_task(task, variant, gt_boxes=False, camera_obs=False, image_size=image_size)
    images, boxes, valid = [], [], []
    try:
        for ep in range(episodes):
            obs = env.reset(seed=seed + ep)
            expert = make_expert(env, noise=0.1, seed=seed + ep)
            expert.reset()
            for t in range(steps):
                if t % every == 0:
                    images.append(env.render_obs()["agentview_image"])
                    b, v = env.render_gt_boxes()
                    boxes.append(b)
                    valid.append(v)
                obs, _, terminated, truncated, _ = env.step(expert.act(obs))
                if terminated or truncated:
                    break
    finally:
        env.close()
    to_t = torch.from_numpy
    return (
        to_t(np.stack(images)).permute(0, 3, 1, 2).contiguous(),
        to_t(np.stack(boxes)),
        to_t(np.stack(valid)),
    )


def draw_samples(
    samples: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], path: Path, k: int = 20
) -> Path:
    """A PNG grid: each RGB frame with its top-k proposals (green) and ground truth (red), label on top;
    returns ``path``."""
    import cv2

    tiles = []
    for label, img, props, gts in samples:
        tile = cv2.resize(np.ascontiguousarray(img), None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
        for x0, y0, x1, y1 in (gts * 2).astype(int):
            cv2.rectangle(tile, (x0, y0), (x1 - 1, y1 - 1), (255, 0, 0), 1)
        for x0, y0, x1, y1 in (props[:k] * 2).astype(int):
            cv2.rectangle(tile, (x0, y0), (x1 - 1, y1 - 1), (0, 255, 0), 1)
        cv2.putText(tile, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(tile)
    cols = 4
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.concatenate([np.concatenate(tiles[i : i + cols], 1) for i in range(0, len(tiles), cols)], 0)
    return atomic_write_image(path, np.ascontiguousarray(grid[..., ::-1]))


def _table(rows: list[dict], key: str) -> list[str]:
    head = "| task | variant | frames | GT boxes | " + " | ".join(f"K={k}" for k in KS) + " |"
    lines = [head, "|" + "---|" * (4 + len(KS))]
    for r in rows:
        cells = " | ".join(f"{100 * v:.1f}" for v in r[key])
        lines.append(f"| {r['task']} | {r['variant']} | {r['frames']} | {r[key + '_gt']} | {cells} |")
    return lines


def write_report(rows: list[dict], meta: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    md = [
        f"# Proposal recall at IoU 0.5 ({meta['source']})",
        "",
        f"Command: `{meta['command']}`",
        "",
        "## All ground-truth boxes (the paper's measure; robot parts included)",
        "",
    ]
    md += _table(rows, "recall")
    md += ["", "## Admissible ground truth only (16 < area < H*W/4 px^2)", ""] + _table(
        rows, "recall_admissible"
    )
    worst = []
    for r in rows:
        inst = r.get("by_instance_k20") or {}
        ranked = sorted((h / n, name, h, n) for name, (h, n) in inst.items() if n >= 10)
        worst.append(
            f"| {r['task']} | {r['variant']} | "
            + ", ".join(f"{name} {100 * rate:.0f}% ({h}/{n})" for rate, name, h, n in ranked[:5])
            + " |"
        )
    if any(r.get("by_instance_k20") for r in rows):
        md += [
            "",
            "## Least-recalled ground-truth instances at K=20 (visible in >= 10 frames)",
            "",
            "| task | variant | instance recall (recalled / visible frames) |",
            "|---|---|---|",
            *worst,
        ]
    md += [
        "",
        "## Paper (a detector pretrained on natural images), all GT",
        "",
        "| task | " + " | ".join(f"K={k}" for k in KS) + " |",
        "|" + "---|" * (1 + len(KS)),
    ]
    md += [f"| {t} | " + " | ".join(str(v) for v in vals) + " |" for t, vals in PAPER.items()]
    for name, text in (
        ("rpn_recall.md", "\n".join(md) + "\n"),
        ("rpn_recall.json", json.dumps(dict(meta=meta, rows=rows), indent=2)),
    ):
        atomic_write_text(out / name, text)


def cached_frames(task: str, variant: str, args: argparse.Namespace):
    """collect_frames, stored in / reused from ``args.cache`` (keyed by all collection settings) when given."""
    key = (
        f"{task}_{variant}_s{args.seed}_e{args.episodes}_t{args.steps}_n{args.every}_{args.image_size}px.npz"
    )
    path = Path(args.cache) / key if args.cache else None
    if path is not None and path.exists():
        d = np.load(path)
        return torch.from_numpy(d["images"]), torch.from_numpy(d["boxes"]), torch.from_numpy(d["valid"])
    images, gt, valid = collect_frames(
        task, variant, args.episodes, args.steps, args.every, args.seed, args.image_size
    )
    if path is not None:
        with atomic_path(path) as tmp:
            np.savez_compressed(tmp, images=images.numpy(), boxes=gt.numpy(), valid=valid.numpy())
    return images, gt, valid


def evaluate(model, args: argparse.Namespace) -> tuple[list[dict], list]:
    rows, samples = [], []
    model.configure(k=max(KS))
    for task in args.tasks:
        for variant in args.variants:
            t0 = time.time()
            try:
                images, gt, valid = cached_frames(task, variant, args)
            except (ImportError, ValueError, KeyError) as exc:
                logger.warning("skipping %s/%s: %s", task, variant, exc)
                continue
            props = torch.cat([model(images[i : i + 64])[0] for i in range(0, images.shape[0], 64)])
            size = tuple(images.shape[-2:])
            hits, total = recall_counts(props, gt, valid)
            hits_a, total_a = recall_counts(props, gt, admissible(gt, valid, size))
            slot_hits, slot_seen = recall_by_slot(props, gt, valid, k=20)
            names = instance_names(task, variant)
            by_instance = {
                (names[i] if i < len(names) else f"slot{i}"): [int(slot_hits[i]), int(slot_seen[i])]
                for i in np.nonzero(slot_seen)[0]
            }
            rows.append(
                dict(
                    task=task,
                    variant=variant,
                    frames=int(images.shape[0]),
                    recall=[h / max(total, 1) for h in hits.tolist()],
                    recall_gt=total,
                    recall_admissible=[h / max(total_a, 1) for h in hits_a.tolist()],
                    recall_admissible_gt=total_a,
                    by_instance_k20=by_instance,
                )
            )
            logger.info(
                "%s/%s: %d frames, K=20 recall %.3f (%.0f s)",
                task,
                variant,
                images.shape[0],
                rows[-1]["recall"][KS.index(20)],
                time.time() - t0,
            )
            for i in np.linspace(0, images.shape[0] - 1, 2).astype(int):
                samples.append(
                    (
                        f"{task}/{variant}",
                        images[i].permute(1, 2, 0).numpy(),
                        props[i].numpy(),
                        gt[i][valid[i]].numpy(),
                    )
                )
    return rows, samples


def build_parser() -> argparse.ArgumentParser:
    tasks, variants = COMMON["task"][1]["choices"], COMMON["variant"][1]["choices"]
    p = command_parser("viola-rl rpn recall", __doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="RPN state dict (default: the shipped weights)")
    p.add_argument("--checkpoint", default=None, help="score a torchvision detection checkpoint instead")
    p.add_argument(
        "--arch", default="fasterrcnn_resnet50_fpn", help="torchvision architecture of --checkpoint"
    )
    p.add_argument("--tasks", nargs="+", default=list(tasks), choices=tasks, metavar="TASK",
                   help="tasks to score")  # fmt: skip
    p.add_argument("--variants", nargs="+", default=["canonical", "distractor"], choices=variants,
                   metavar="VARIANT", help="variants of each task to score")  # fmt: skip
    p.add_argument("--episodes", type=int, default=3, help="expert episodes per task and variant")
    p.add_argument("--steps", type=int, default=150, help="expert steps per episode")
    p.add_argument("--every", type=int, default=10, help="keep every n-th frame")
    add_common(
        p, "seed", "out", "threads",
        seed={"default": 50_000, "help": "first reset seed (fresh scenes, not the stored evaluation ones)"},
        out={"default": "results", "help": "folder of rpn_recall.{md,json} and rpn_recall_samples.png"},
    )  # fmt: skip
    p.add_argument("--image-size", type=int, default=128, help="side in pixels of the frames")
    p.add_argument(
        "--cache", default=None, help="folder to keep/reuse the collected frames (e.g. runs/recall_frames)"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    if args.checkpoint:
        from viola_rl.proposals.torchvision_ckpt import load_torchvision_checkpoint

        model, source = load_torchvision_checkpoint(args.checkpoint, args.arch), f"torchvision:{args.arch}"
    else:
        from viola_rl.proposals.rpn import DEFAULT_WEIGHTS, load_pretrained_rpn, weights_digest

        weights = Path(args.weights or DEFAULT_WEIGHTS)
        model = load_pretrained_rpn(weights)
        source = f"sim_rpn:{weights_digest(weights)} ({weights.name}, proposal NMS IoU {model.nms_iou})"
    rows, samples = evaluate(model, args)
    if not rows:
        logger.error("no task could be evaluated")
        return 1
    out = Path(args.out)
    meta = dict(source=source, command="viola-rl rpn recall " + " ".join(argv), iou=0.5, ks=list(KS))
    write_report(rows, meta, out)
    draw_samples(samples, out / "rpn_recall_samples.png")
    logger.info("wrote %s/rpn_recall.{md,json} and rpn_recall_samples.png", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
