"""Add proposals to every demo of a robomimic HDF5 dataset (``viola-rl propose --dataset PATH``).

Writes ``data/demo_i/obs/proposals`` (T, K, 4) float32 XYXY pixels and ``obs/proposal_scores`` (T, K)
float32, computed in batches from ``obs/agentview_image`` (T, H, W, 3) uint8. The ``data`` group records
``proposal_source`` and ``proposal_k``; a demo whose ``proposals`` already carry the same ``source`` and ``k``
attributes is skipped.

Crash safety: an HDF5 file open for writing can be left unreadable by a process killed mid-write, so the
dataset is never modified in place. Each demo's proposals go to an atomic shard ``<path>.proposals.parts/
<demo>.npz`` as they are computed (a rerun after a kill reuses them); once all are there, a copy of the dataset
gets every demo's proposals and is ``os.replace``d onto ``path`` (:func:`viola_rl.atomic.atomic_path`, so the
disk needs room for a second copy for a moment). At any kill point ``path`` is the old dataset or the complete
new one. A rerun with nothing to do opens the file read-only and writes nothing. The run holds the dataset's
:class:`~viola_rl.atomic.OutputLock`, so a second writer of the same file is refused.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from viola_rl.args import add_common, command_parser
from viola_rl.atomic import OutputLock, atomic_path, remove_stale_temporaries
from viola_rl.keys import PROPOSAL_SCORES, PROPOSALS
from viola_rl.proposals.base import DEFAULT_K, ProposalModel

logger = logging.getLogger(__name__)

BOXES_KEY, SCORES_KEY = PROPOSALS, PROPOSAL_SCORES


def _frames(f: h5py.File, name: str, image_key: str) -> h5py.Dataset:
    """``data/<name>/obs/<image_key>``, checked to be (T, H, W, 3) uint8 frames (:class:`DatasetError` else)."""
    from viola_rl.data.hdf5 import DatasetError, obs_problem

    grp = f["data"][name]
    obs = grp["obs"] if "obs" in grp else {}
    if image_key not in obs:
        raise DatasetError(
            f"{f.filename}: data/{name}/obs has no {image_key!r} (keys: {sorted(obs.keys())}); pass the key of "
            "the workspace camera's frames (--image-key)"
        )
    problem = obs_problem(image_key, obs[image_key].shape, obs[image_key].dtype)
    if problem is not None:
        raise DatasetError(f"{f.filename}: data/{name}/{problem}")
    return obs[image_key]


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
    for key, arr in ((SCORES_KEY, scores), (BOXES_KEY, boxes)):
        if key in obs:
            del obs[key]
        obs.create_dataset(key, data=arr.astype(np.float32))
        obs[key].attrs.update(source=source, k=k)


def parts_dir(path: str | Path) -> Path:
    """Where :func:`propose_dataset` keeps the per-demo proposals of an unfinished run of ``path``."""
    return Path(f"{path}.proposals.parts")


def _load_part(part: Path, source: str, k: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A shard's (boxes, scores) when it holds this ``source`` and ``k`` (shards are written atomically)."""
    if not part.is_file():
        return None
    with np.load(part) as d:
        if str(d["source"]) != source or int(d["k"]) != k:
            return None
        return d["boxes"], d["scores"]


def propose_dataset(
    path: str | Path,
    model: ProposalModel,
    source: str,
    k: int = DEFAULT_K,
    batch_size: int = 64,
    image_key: str = "agentview_image",
    progress: bool = True,
) -> dict[str, int]:
    """Add proposals to every demo of the robomimic HDF5 file at ``path``; returns counts written/skipped
    (see the module docstring for how an interrupted run resumes)."""
    from viola_rl.data.hdf5 import demo_names, open_dataset

    path = Path(path)
    parts = parts_dir(path)
    with OutputLock(path, "another writer of this dataset (viola-rl propose?)"):
        model.configure(k=k)
        remove_stale_temporaries(path)
        with open_dataset(path, "r") as f:  # read-only: the dataset changes only by the replace below
            demos = demo_names(f)  # DatasetError without a data/ group
            data = f["data"]
            for name in demos:
                _frames(f, name, image_key)  # every demo's frames checked before any work
            todo = [n for n in demos if not has_proposals(data[n]["obs"], source, k)]
            stale_attrs = (
                data.attrs.get("proposal_source") != source or int(data.attrs.get("proposal_k", -1)) != k
            )
            bar = tqdm(todo, desc="propose", unit="demo", disable=not progress)
            for name in bar:
                part = parts / f"{name}.npz"
                if _load_part(part, source, k) is not None:
                    continue  # computed by a run that was interrupted before the dataset was replaced
                images = _frames(f, name, image_key)[()]
                boxes, scores = propose_images(model, images, batch_size)
                with atomic_path(part) as tmp:
                    np.savez(tmp, boxes=boxes.astype(np.float32), scores=scores.astype(np.float32),
                             source=np.str_(source), k=np.int64(k))  # fmt: skip
                bar.set_postfix(frames=images.shape[0])
        if todo or stale_attrs:
            with atomic_path(path) as tmp:
                shutil.copyfile(path, tmp)
                with h5py.File(tmp, "r+") as f:
                    for name in todo:
                        boxes, scores = _load_part(parts / f"{name}.npz", source, k)
                        _write_demo(f["data"][name]["obs"], boxes, scores, source, k)
                    f["data"].attrs["proposal_source"] = source
                    f["data"].attrs["proposal_k"] = k
        shutil.rmtree(parts, ignore_errors=True)
    written, skipped = len(todo), len(demos) - len(todo)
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
    from viola_rl.data.hdf5 import DatasetError, demo_names, open_dataset

    with open_dataset(path) as f:
        names = demo_names(f)
        if not names:
            raise DatasetError(f"{path}: no demo_<i> groups in data/; collect demos with `viola-rl collect`")
        return int(_frames(f, names[0], image_key).shape[2])


def source_from_args(args: argparse.Namespace) -> str:
    """The source string the proposals of these arguments get (it names the weights' content hash)."""
    if args.checkpoint:
        return f"torchvision:{args.arch}:{_file_digest(Path(args.checkpoint))}"
    return sim_rpn_source(args.weights)


def model_from_args(args: argparse.Namespace, image_size: int) -> tuple[ProposalModel, str]:
    """The proposal model and its source string (which names the weights' content hash). The sim RPN sees
    ``image_size`` frames as the agent does at inference (upsampled to its training size when smaller)."""
    if args.checkpoint:
        from viola_rl.proposals.torchvision_ckpt import load_torchvision_checkpoint

        return load_torchvision_checkpoint(Path(args.checkpoint), args.arch), source_from_args(args)
    from viola_rl.proposals.rpn import pretrained_proposals

    return pretrained_proposals(image_size, args.k, path=args.weights), source_from_args(args)


def is_proposed(path: str | Path, source: str, k: int) -> bool:
    """Whether every demo of ``path`` (opened read-only) already has proposals of ``source`` and ``k``."""
    from viola_rl.data.hdf5 import demo_names, open_dataset

    with open_dataset(path, "r") as f:
        if "data" not in f:
            return False
        data = f["data"]
        done = all(has_proposals(data[n]["obs"], source, k) for n in demo_names(f))
        return (
            done
            and data.attrs.get("proposal_source") == source
            and int(data.attrs.get("proposal_k", -1)) == k
        )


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
        from viola_rl.data.hdf5 import demo_names, open_dataset

        with open_dataset(args.dataset, "r") as f:
            names = demo_names(f)
            args.image_key = (
                detect_obs_keys(f["data"][names[0]]["obs"]).workspace if names else "agentview_image"
            )
    if is_proposed(args.dataset, source_from_args(args), args.k):  # before the model is built: a quick no-op
        logger.info("%s: every demo has these proposals already; nothing to do", args.dataset)
        return 0
    model, source = model_from_args(args, _image_size(args.dataset, args.image_key))
    propose_dataset(
        args.dataset, model, source, args.k, args.batch_size, args.image_key, not args.no_progress
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
