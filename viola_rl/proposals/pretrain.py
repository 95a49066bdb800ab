"""Pretrain the class-agnostic RPN on randomised simulation scenes (``viola-rl rpn pretrain``).

Two resumable stages under ``--out`` (default ``runs/rpn_pretrain``):
1. render ``--frames`` frames of :mod:`viola_envs.random_scenes` in chunks (``scenes/chunk_*.npz``; existing
   chunks are kept), each frame with ground-truth boxes from instance segmentation, plus ``--small-frames``
   frames whose objects are mostly small / fixture-like (``scenes_small/``, ``small_object_frac``);
2. train :class:`~viola_rl.proposals.rpn.SimRPN` for ``--steps`` steps (AdamW, cosine schedule, bf16 autocast where the CPU has bf16 hardware,
   horizontal flips + colour jitter), checkpointing to ``ckpt.pt`` every ``--ckpt-every`` steps.
At the end the weights (plain state dict) and a JSON card are written to ``--weights``, then ``done.json``
(the command and the weights' digest): the same command again finds it and does nothing.

Resuming is exact: the checkpoint holds the model, optimiser, schedule, the batch generator and torch's global
RNG (the RPN's anchor sampler draws from it), so a run killed at any point and rerun ends with the weights of an
uninterrupted run, bit for bit (same machine and thread count).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torchvision.transforms.v2 import functional as TF

from viola_rl.args import add_common, command_parser
from viola_rl.atomic import atomic_path, atomic_torch_save, atomic_write_json
from viola_rl.hardware import autocast_dtype
from viola_rl.modules.saved import load_weights_only
from viola_rl.proposals.base import NMS_IOU
from viola_rl.proposals.rpn import (
    COARSE_ANCHOR_SIZES,
    DEFAULT_WEIGHTS,
    FINE_ANCHOR_SIZES,
    SimRPN,
    read_rpn_state,
)

logger = logging.getLogger(__name__)

MAX_BOXES = 40
#: seed offset of the small-object scene chunks (kept apart from the ``--frames`` chunks' seeds)
SMALL_SEED_OFFSET = 50_000


def render_scenes(
    out: Path, frames: int, seed: int, image_size: int, chunk: int = 250, small_object_frac: float = 0.0
) -> list[Path]:
    """Render (or reuse) ``frames`` random-scene frames in chunks; chunk i uses seed ``seed * 100003 + i``
    (``+ SMALL_SEED_OFFSET`` when ``small_object_frac`` > 0, which also allows up to 11 objects per frame)."""
    from viola_envs.random_scenes import RandomSceneGenerator, SceneConfig

    if small_object_frac > 0:
        cfg = SceneConfig(image_size=image_size, small_object_frac=small_object_frac, max_objects=11)
        base_seed = seed * 100003 + SMALL_SEED_OFFSET
    else:
        cfg, base_seed = SceneConfig(image_size=image_size), seed * 100003

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range((frames + chunk - 1) // chunk):
        path = out / f"chunk_{i:04d}.npz"
        paths.append(path)
        if path.exists():
            continue
        t0 = time.time()
        gen = RandomSceneGenerator(seed=base_seed + i, config=cfg)
        n = min(chunk, frames - i * chunk)
        images = np.zeros((n, image_size, image_size, 3), np.uint8)
        boxes = np.zeros((n, MAX_BOXES, 4), np.float32)
        counts = np.zeros(n, np.int64)
        for j in range(n):
            img, b = gen.sample()
            images[j], counts[j] = img, min(len(b), MAX_BOXES)
            boxes[j, : counts[j]] = b[:MAX_BOXES]
        gen.close()
        with atomic_path(path) as tmp:
            np.savez_compressed(tmp, images=images, boxes=boxes, counts=counts)
        logger.info("rendered %s (%d frames, %.1f ms/frame)", path.name, n, 1000 * (time.time() - t0) / n)
    return paths


def load_scenes(paths: list[Path]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    data = [np.load(p) for p in paths]
    images = torch.from_numpy(np.concatenate([d["images"] for d in data])).permute(0, 3, 1, 2).contiguous()
    boxes = torch.from_numpy(np.concatenate([d["boxes"] for d in data]))
    counts = torch.from_numpy(np.concatenate([d["counts"] for d in data]))
    return images, boxes, counts


def _zoom(
    img: torch.Tensor, b: torch.Tensor, zoom: float, r: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """A random square crop of side ``1 - zoom * r[0]`` of the frame, resized back to the frame size; boxes are
    cut to the crop (the part in view, as the evaluation's instance segmentation boxes an object cut by the
    frame edge, however little of it shows) and dropped only when what stays in view is under 2 px wide or
    high or at most 16 px^2 (the proposal filter's smallest box)."""
    _, h, w = img.shape
    side = max(8, int(round(min(h, w) * (1.0 - zoom * float(r[0])))))
    x0 = int(float(r[1]) * (w - side + 1))
    y0 = int(float(r[2]) * (h - side + 1))
    crop = img[:, y0 : y0 + side, x0 : x0 + side].float()[None]
    img = F.interpolate(crop, size=(h, w), mode="bilinear", align_corners=False)[0]
    img = img.round().clamp(0, 255).to(torch.uint8)
    if b.numel() == 0:
        return img, b
    cut = (b - torch.tensor([x0, y0, x0, y0], dtype=b.dtype)).clamp(0, side)
    cut = cut * torch.tensor([w / side, h / side, w / side, h / side], dtype=b.dtype)
    bw, bh = cut[:, 2] - cut[:, 0], cut[:, 3] - cut[:, 1]
    keep = (bw >= 2) & (bh >= 2) & (bw * bh > 16)
    return img, cut[keep]


def augment(images: torch.Tensor, boxes: list[torch.Tensor], gen: torch.Generator, zoom: float = 0.0):
    """Horizontal flip (p 0.5) and per-image colour jitter (0.3, 0.3, 0.3, hue 0.05) like the demonstrations;
    with ``zoom`` > 0 also, with probability 0.5, a zoom-in crop (:func:`_zoom`): objects cut by the frame
    edge and larger on screen, as the tasks' frames have them."""
    w = images.shape[-1]
    out_imgs, out_boxes = [], []
    for img, b in zip(images, boxes):
        r = torch.rand(5, generator=gen)
        if r[0] < 0.5:
            img = img.flip(-1)
            b = torch.stack([w - b[:, 2], b[:, 1], w - b[:, 0], b[:, 3]], dim=1)
        if zoom > 0:
            # drawn whatever the coin says, so the rest of the stream does not depend on it
            rz = torch.rand(4, generator=gen)
            if rz[3] < 0.5:
                img, b = _zoom(img, b, zoom, rz)
        img = TF.adjust_brightness(img, float(0.7 + 0.6 * r[1]))
        img = TF.adjust_contrast(img, float(0.7 + 0.6 * r[2]))
        img = TF.adjust_saturation(img, float(0.7 + 0.6 * r[3]))
        img = TF.adjust_hue(img, float(-0.05 + 0.1 * r[4]))
        out_imgs.append(img)
        out_boxes.append(b)
    return torch.stack(out_imgs), out_boxes


def read_checkpoint(ckpt_path: Path) -> dict:
    """A pretraining checkpoint (:func:`train` writes it), refused clearly when it is not one."""
    return load_weights_only(
        ckpt_path, "RPN pretraining checkpoint", "delete it to start the pretraining afresh"
    )


def train(model: SimRPN, data, args: argparse.Namespace, ckpt_path: Path) -> None:
    images, boxes, counts = data
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.steps, pct_start=0.05)
    gen = torch.Generator().manual_seed(args.seed)
    step = 0
    if ckpt_path.exists():
        ck = read_checkpoint(ckpt_path)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        gen.set_state(ck["gen"])
        if "torch_rng" in ck:  # checkpoints from before it was kept resume with a fresh global RNG
            torch.set_rng_state(ck["torch_rng"])
        step = int(ck["step"])
        logger.info("resumed from %s at step %d", ckpt_path, step)
    model.train()
    t0, run = time.time(), 0.0
    while step < args.steps:
        idx = torch.randint(0, images.shape[0], (args.batch,), generator=gen)
        tgt = [boxes[i, : counts[i]] for i in idx]
        imgs, tgt = augment(images[idx], tgt, gen, zoom=args.zoom)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            losses = model.losses(imgs, [{"boxes": b} for b in tgt])
        loss = sum(v.float() for v in losses.values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        sched.step()
        step += 1
        lv = float(loss.detach())
        run = 0.98 * run + 0.02 * lv if step > 1 else lv
        if step % 50 == 0:
            logger.info("step %d/%d loss %.4f (%.2f s/step)", step, args.steps, run, (time.time() - t0) / 50)
            t0 = time.time()
        if step % args.ckpt_every == 0 or step == args.steps:
            atomic_torch_save(
                dict(
                    model=model.state_dict(),
                    opt=opt.state_dict(),
                    sched=sched.state_dict(),
                    gen=gen.get_state(),
                    torch_rng=torch.get_rng_state(),  # the anchor sampler's (torchvision draws from it)
                    step=step,
                ),
                ckpt_path,
            )


def build_model(args: argparse.Namespace) -> SimRPN:
    """The RPN the arguments describe (two levels unless ``--fine-anchor-sizes`` is given empty)."""
    return SimRPN(anchor_sizes=tuple(args.anchor_sizes), fine_anchor_sizes=tuple(args.fine_anchor_sizes))


def init_from(model: SimRPN, path: Path) -> dict:
    """Copy every tensor of the state dict at ``path`` whose name and shape match ``model`` (warm start, e.g.
    the single-level weights into the two-level model); returns the init weights' card plus what was copied."""
    state = read_rpn_state(path)
    own = model.state_dict()
    if model.fine is not None and not any(k.startswith("fine.") for k in state):
        # single-level weights: their one head (rpn.head.*) is the two-level model's stride-8 head (rpn.head.1.*)
        state = {
            ("rpn.head.1." + k[len("rpn.head.") :] if k.startswith("rpn.head.") else k): v
            for k, v in state.items()
        }
    match = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    if not match:
        raise ValueError(f"--init {path}: no tensor matches the model; is it a SimRPN state dict?")
    model.load_state_dict(match, strict=False)
    fresh = sorted({k.rsplit(".", 2)[0] for k in own if k not in match})
    logger.info("init from %s: %d/%d tensors copied, fresh: %s", path, len(match), len(own), fresh)
    card_path = path.with_suffix(".json")
    card = json.loads(card_path.read_text()) if card_path.exists() else {}
    return dict(
        path=str(path),
        copied_tensors=len(match),
        fresh_modules=fresh,
        init_card={k: card.get(k) for k in ("command", "seed", "training_data", "training", "wall_time_s")},
    )


def write_weights(
    model: SimRPN, args: argparse.Namespace, wall_s: float, n_frames: int, n_small: int = 0
) -> None:
    path = Path(args.weights)
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    atomic_torch_save(state, path)
    card = {
        "name": "viola_rl sim-pretrained class-agnostic RPN",
        "model_config": model.config,
        "command": "viola-rl rpn pretrain " + " ".join(args.argv),
        "seed": args.seed,
        "training_data": (
            f"{n_frames} frames ({args.image_size} px) of viola_envs.random_scenes: random robosuite objects "
            "(primitives, xml objects: bottle/can/bread/milk/cereal/lemon/nuts/plate, composites: bins, pots, "
            "hollow cylinders, flat plates), random colours/textures/lighting, camera poses near the tasks' "
            "agentview, random Panda arm poses and gripper openings; ground-truth boxes from instance "
            "segmentation (one per object, the arm, the gripper, the mount, as robosuite splits instances). "
            + (
                f"Plus {n_small} frames with small_object_frac {args.small_object_frac} (up to 11 objects): "
                "small cubes and loaves, thin levers, flat buttons, thin plates, small balls and cylinders. "
                if n_small
                else ""
            )
            + "The tasks' own object layouts were not used."
        ),
        "proposal_nms_iou": args.proposal_nms_iou,
        "frames": n_frames,
        "small_frames": n_small,
        "init": getattr(args, "init_info", None),
        "training": dict(
            steps=args.steps,
            batch=args.batch,
            lr=args.lr,
            bf16=args.bf16,
            augment="hflip + colour jitter 0.3/0.3/0.3/0.05"
            + (f" + zoom-in crops (p 0.5, side {1 - args.zoom:.2f}-1 of the frame)" if args.zoom > 0 else ""),
        ),
        "wall_time_s": round(wall_s, 1),
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
    }
    atomic_write_json(path.with_suffix(".json"), card, indent=2)
    logger.info("wrote %s and its card", path)


def export_checkpoint(ckpt_path: Path, args: argparse.Namespace) -> int:
    """Write the weights + card from a (possibly unfinished) training checkpoint."""
    if not ckpt_path.exists():
        logger.error("no checkpoint at %s: run the pretraining first", ckpt_path)
        return 1
    ck = read_checkpoint(ckpt_path)
    model = build_model(args)
    args.init_info = init_from(model, Path(args.init)) if args.init else None
    model.load_state_dict(ck["model"])
    model.eval()
    args.steps_done = int(ck["step"])
    write_weights(model, args, float("nan"), args.frames, args.small_frames)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = command_parser("viola-rl rpn pretrain", __doc__.splitlines()[0])
    add_common(
        p, "out", "seed", "threads",
        out={"default": "runs/rpn_pretrain", "help": "work folder (rendered scenes + checkpoint); re-running resumes"},
        seed={"help": "seed of the rendered scenes, the initialisation and the batches"},
    )  # fmt: skip
    p.add_argument(
        "--weights",
        default=str(DEFAULT_WEIGHTS),
        help="where the final state dict + its JSON card are written",
    )
    p.add_argument("--frames", type=int, default=4000, help="random-scene frames to render and train on")
    p.add_argument("--small-frames", type=int, default=1000, help="extra frames of mostly small objects")
    p.add_argument("--small-object-frac", type=float, default=0.6,
                   help="probability that an object of the extra frames is a small / fixture-like one")  # fmt: skip
    p.add_argument("--anchor-sizes", type=int, nargs="+", default=list(COARSE_ANCHOR_SIZES),
                   help="anchor sides in pixels of the stride-8 level")  # fmt: skip
    p.add_argument(
        "--fine-anchor-sizes",
        type=int,
        nargs="*",
        default=list(FINE_ANCHOR_SIZES),
        help="anchor sides in pixels of the stride-4 level; give none for the single stride-8 level of the "
        "first weights",
    )
    p.add_argument("--steps", type=int, default=3000, help="training steps (AdamW, one-cycle schedule)")
    p.add_argument("--batch", type=int, default=32, help="frames per training step")
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate of the one-cycle schedule")
    p.add_argument(
        "--zoom",
        type=float,
        default=0.0,
        help="zoom-in crop augmentation: crops down to 1 - ZOOM of the frame (0: none)",
    )
    p.add_argument(
        "--proposal-nms-iou",
        type=float,
        default=NMS_IOU,
        help="IoU of the proposal filter's NMS recorded in the weights card (what acting with them uses)",
    )
    p.add_argument("--image-size", type=int, default=128, help="side in pixels of the rendered frames")
    p.add_argument("--init", default=None, help="warm start: state dict whose matching tensors are copied")
    p.add_argument("--ckpt-every", type=int, default=100, help="training steps between checkpoints")
    p.add_argument(
        "--precision", choices=("auto", "bf16", "fp32"), default="auto",
        help="autocast of the training step; auto: bf16 only on a CPU with bf16 hardware",
    )  # fmt: skip
    p.add_argument("--no-bf16", dest="bf16", action="store_false", help="same as --precision fp32")
    p.add_argument(
        "--export-only", action="store_true", help="write --weights from the current checkpoint and stop"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    # bf16 autocast is several times slower than fp32 on CPUs without bf16 hardware: the hardware decides
    args.bf16 = args.bf16 and autocast_dtype("cpu", args.precision) == torch.bfloat16
    args.argv = argv
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    if args.export_only:
        return export_checkpoint(out / "ckpt.pt", args)
    done_path = out / "done.json"
    if _finished(done_path, args):
        logger.info("%s: this command already finished (%s); nothing to do", out, args.weights)
        return 0
    t0 = time.time()
    timing_path = out / "wall_time.json"
    prior = json.loads(timing_path.read_text())["wall_s"] if timing_path.exists() else 0.0
    paths = render_scenes(out / "scenes", args.frames, args.seed, args.image_size)
    if args.small_frames > 0:
        paths += render_scenes(
            out / "scenes_small",
            args.small_frames,
            args.seed,
            args.image_size,
            small_object_frac=args.small_object_frac,
        )
    data = load_scenes(paths)
    logger.info("scenes: %d frames, %.1f boxes/frame", data[0].shape[0], float(data[2].float().mean()))
    model = build_model(args)
    args.init_info = init_from(model, Path(args.init)) if args.init else None
    train(model, data, args, out / "ckpt.pt")
    wall = prior + time.time() - t0
    atomic_write_json(timing_path, {"wall_s": wall}, indent=None)
    model.eval()
    write_weights(model, args, wall, args.frames, args.small_frames)
    atomic_write_json(
        done_path, {"argv": args.argv, "weights": str(args.weights), "sha256": _sha(args.weights)}
    )
    return 0


def _sha(path: str | Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _finished(done_path: Path, args: argparse.Namespace) -> bool:
    """Whether ``done.json`` says this very command finished and its weights file is still the one it wrote."""
    if not done_path.is_file():
        return False
    done = json.loads(done_path.read_text())
    weights = Path(args.weights)
    return done.get("argv") == args.argv and weights.is_file() and done.get("sha256") == _sha(weights)


if __name__ == "__main__":
    raise SystemExit(main())
