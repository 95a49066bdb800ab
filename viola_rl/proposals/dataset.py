"""Add proposals to every demo of a robomimic HDF5 dataset (``viola-rl propose --dataset PATH``).

Writes ``data/demo_i/obs/proposals`` (T, K, 4) float32 XYXY pixels and ``obs/proposal_scores`` (T, K)
float32, computed in batches from ``obs/agentview_image`` (T, H, W, 3) uint8. Resumable: a demo whose
``proposals`` dataset already carries the same ``source`` and ``k`` attributes is skipped. Each demo is written
under temporary names first and renamed into place only when complete, with its attributes (the completion
mark) set last, and the file is flushed after every demo, so an interrupted run leaves no half-written
``proposals`` dataset behind. The ``data`` group records ``proposal_source`` and ``proposal_k``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from viola_rl.args import add_common, command_parser
from viola_rl.keys import PROPOSAL_SCORES, PROPOSALS
from viola_rl.proposals.base import DEFAULT_K, ProposalModel

logger = logging.getLogger(__name__)

BOXES_KEY, SCORES_KEY = PROPOSALS, PROPOSAL_SCORES


def _demo_names(data: h5py.Group) -> list[str]:
    names = [n for n in data.keys() if n.startswith("demo_")]
    return sorted(names, key=lambda n: int(n.split("_")[1]) if n.split("_")[1].isdigit() else n)


def has_proposals(obs: h5py.Group, source: str, k: int) -> bool:
    """True when ``obs`` holds complete proposals of this ``source`` and ``k``."""
    if BOXES_KEY not in obs or SCORES_KEY not in obs:
        return False
    attrs = obs[BOXES_KEY].attrs
    return attrs.get("source") == source and int(attrs.get("k", -1)) == k


def propose_images(
    model: ProposalModel, images: np.ndarray, batch_size: int
) -> tuple[np.ndarray, np.ndarray]:
    """(T, H, W, 3) uint8 -> boxes (T, K, 4) float32, scores (T, K) float32."""
    boxes, scores = [], []
    for i in range(0, images.shape[0], batch_size):
        x = torch.from_numpy(np.ascontiguousarray(images[i : i + batch_size])).permute(0, 3, 1, 2)
        b, s = model(x)
        boxes.append(b.float().numpy())
        scores.append(s.float().numpy())
    return np.concatenate(boxes), np.concatenate(scores)


def _write_demo(obs: h5py.Group, boxes: np.ndarray, scores: np.ndarray, source: str, k: int) -> None:
    for key in (BOXES_KEY + "__tmp", SCORES_KEY + "__tmp"):
        if key in obs:
            del obs[key]
    obs.create_dataset(SCORES_KEY + "__tmp", data=scores.astype(np.float32))
    obs.create_dataset(BOXES_KEY + "__tmp", data=boxes.astype(np.float32))
    for key in (SCORES_KEY, BOXES_KEY):
        if key in obs:
            del obs[key]
        obs.move(key + "__tmp", key)
    obs[SCORES_KEY].attrs.update(source=source, k=k)
    obs[BOXES_KEY].attrs.update(source=source, k=k)  # written last: marks the demo as complete


def propose_dataset(
    path: str | Path,
    model: ProposalModel,
    source: str,
    k: int = DEFAULT_K,
    batch_size: int = 64,
    image_key: str = "agentview_image",
    progress: bool = True,
) -> dict[str, int]:
    """Add proposals to every demo of the robomimic HDF5 file at ``path``; returns counts written/skipped."""
    model.configure(k=k)
    written = skipped = 0
    with h5py.File(path, "r+") as f:
        if "data" not in f:
            raise ValueError(f"{path} is not a robomimic dataset (no 'data' group)")
        data = f["data"]
        demos = _demo_names(data)
        bar = tqdm(demos, desc="propose", unit="demo", disable=not progress)
        for name in bar:
            obs = data[name]["obs"]
            if image_key not in obs:
                raise KeyError(f"{path}: {name}/obs has no {image_key!r} (keys: {sorted(obs.keys())})")
            if has_proposals(obs, source, k):
                skipped += 1
                continue
            images = obs[image_key][()]
            boxes, scores = propose_images(model, images, batch_size)
            _write_demo(obs, boxes, scores, source, k)
            f.flush()
            written += 1
            bar.set_postfix(frames=images.shape[0])
        data.attrs["proposal_source"] = source
        data.attrs["proposal_k"] = k
    logger.info("%s: proposals written for %d demos, %d already present", path, written, skipped)
    return dict(written=written, skipped=skipped)


def _file_digest(path: Path) -> str:
    from viola_rl.proposals.rpn import weights_digest

    return weights_digest(path)


def sim_rpn_source(weights: str | Path | None = None) -> str:
    """Source string of proposals from sim-RPN weights (default: the shipped ones): it names their content
    hash, so a dataset proposed with other weights is recomputed rather than skipped."""
    from viola_rl.proposals.rpn import DEFAULT_WEIGHTS

    return f"sim_rpn:{_file_digest(Path(weights) if weights else DEFAULT_WEIGHTS)}"


def _image_size(path: str | Path, image_key: str) -> int:
    with h5py.File(path, "r") as f:
        first = next(iter(f["data"].values()))
        return int(first["obs"][image_key].shape[2])


def model_from_args(args: argparse.Namespace, image_size: int) -> tuple[ProposalModel, str]:
    """The proposal model and its source string (which names the weights' content hash). The sim RPN sees
    ``image_size`` frames as the agent does at inference (upsampled to its training size when smaller)."""
    if args.checkpoint:
        from viola_rl.proposals.torchvision_ckpt import load_torchvision_checkpoint

        path = Path(args.checkpoint)
        return load_torchvision_checkpoint(path, args.arch), f"torchvision:{args.arch}:{_file_digest(path)}"
    from viola_rl.proposals.rpn import pretrained_proposals

    return pretrained_proposals(image_size, args.k, path=args.weights), sim_rpn_source(args.weights)


def build_parser() -> argparse.ArgumentParser:
    p = command_parser("viola-rl propose", __doc__.splitlines()[0])
    add_common(
        p, "dataset", "threads", "progress",
        dataset={"required": True, "help": "robomimic-layout HDF5 file of demonstrations (modified in place)"},
    )  # fmt: skip
    p.add_argument("--k", type=int, default=DEFAULT_K, help="proposals kept per frame")
    p.add_argument("--batch-size", type=int, default=64, help="frames per forward pass of the proposal model")
    p.add_argument("--weights", default=None, help="sim-RPN state dict (default: the shipped weights)")
    p.add_argument(
        "--checkpoint", default=None, help="propose with a torchvision detection checkpoint instead"
    )
    p.add_argument(
        "--arch", default="fasterrcnn_resnet50_fpn", help="torchvision architecture of --checkpoint"
    )
    p.add_argument(
        "--image-key", default=None,
        help="obs key of the frames to propose on (default: the file's workspace camera, agentview_image if present)",
    )  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    if not Path(args.dataset).is_file():
        raise FileNotFoundError(f"dataset not found: {args.dataset}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    if args.image_key is None:
        from viola_rl.data.describe import detect_obs_keys

        with h5py.File(args.dataset, "r") as f:
            args.image_key = detect_obs_keys(next(iter(f["data"].values()))["obs"]).workspace
    model, source = model_from_args(args, _image_size(args.dataset, args.image_key))
    propose_dataset(
        args.dataset, model, source, args.k, args.batch_size, args.image_key, not args.no_progress
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
