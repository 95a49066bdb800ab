"""What the policy saw: per-object coverage of a dataset's stored proposals, on the demo frames themselves.

    python benchmarks/proposal_coverage.py \
        v3=outputs/bc_sorting/cpu/sorting_64px_50demos_noise0.05.hdf5 \
        current=outputs/bc_sorting_rpn137/cpu/sorting_64px_50demos_noise0.05.hdf5 \
        --demos 0:50:2 --out results/proposal_coverage_sorting

``viola-rl rpn recall`` scores an RPN on fresh 128 px frames at K = 20. A policy, though, learns from the
boxes ``viola-rl propose`` stored in its dataset, at the dataset's image size and K (the ``cpu`` preset: 64 px
frames, upsampled to 128 for the RPN, K = 10). This script re-creates each demo frame's ground truth from the
stored MuJoCo ``states`` (set state, forward, one segmentation render of ``agentview``: no physics is
stepped) and scores the stored ``obs/proposals`` against it, per ground-truth instance (each object, the arm,
its gripper, the mount):

- recall at K and at K/2 (a proposal with IoU >= 0.5 among the first K, by score),
- the median over frames of the best IoU of any of the K proposals,
- flips per step: how often an instance is covered in one frame and not the next (or the reverse), over
  consecutive frames where it is visible: a policy reads the last frames together, so an object that blinks
  in and out of the region tokens is a noisier input than one that is always or never there.

Several ``name=dataset`` arguments are compared on the same demos (their ``states`` must match: the same
demonstrations proposed by different RPNs). Writes ``<out>.json`` and ``<out>.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import h5py
import numpy as np
import torch
from torchvision.ops import box_iou

from viola_rl.atomic import atomic_write_json, atomic_write_text
from viola_rl.hardware import machine_info, machine_line

os.environ.setdefault("MUJOCO_GL", "egl")


def _attr(f: h5py.File, name: str):
    value = f["data"].attrs.get(name)
    return value.decode() if isinstance(value, bytes) else value


def dataset_info(path: str) -> dict:
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise SystemExit(f"{path}: not a robomimic-layout HDF5 file (no 'data' group)")
        env_args = json.loads(_attr(f, "env_args"))
        if _attr(f, "proposal_source") is None or "proposals" not in f["data/demo_0/obs"]:
            raise SystemExit(
                f"{path}: has no stored proposals; run `viola-rl propose --dataset {path}` first"
            )
        return {
            "task": env_args["env_kwargs"]["task"],
            "variant": env_args["env_kwargs"].get("variant", "canonical"),
            "image_size": int(env_args["env_kwargs"]["image_size"]),
            "k": int(_attr(f, "proposal_k")),
            "proposal_source": _attr(f, "proposal_source"),
            "demos": len(f["data"]),
        }


def ground_truth(env, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, M, 4) XYXY boxes and (T, M) visibility of every instance slot, from flat MuJoCo states."""
    sim = env.env.sim
    boxes, valid = [], []
    for state in states:
        sim.set_state_from_flattened(state)
        sim.forward()
        b, v = env.env.render_gt_boxes()
        boxes.append(b)
        valid.append(v)
    return np.stack(boxes), np.stack(valid)


def coverage(proposals: np.ndarray, gt: np.ndarray, valid: np.ndarray, k: int) -> dict[str, np.ndarray]:
    """Per-slot counts for one demo: visible frames, covered at k and k//2, flips, consecutive visible pairs,
    and each visible frame's best IoU (a list per slot)."""
    t, m = valid.shape
    best = np.zeros((t, m), dtype=np.float32)
    cover_k = np.zeros((t, m), dtype=bool)
    cover_half = np.zeros((t, m), dtype=bool)
    for i in range(t):
        idx = np.nonzero(valid[i])[0]
        if idx.size == 0:
            continue
        iou = box_iou(
            torch.from_numpy(gt[i, idx]).float(), torch.from_numpy(proposals[i, :k]).float()
        ).numpy()
        best[i, idx] = iou.max(axis=1)
        cover_k[i, idx] = iou.max(axis=1) >= 0.5
        cover_half[i, idx] = iou[:, : max(k // 2, 1)].max(axis=1) >= 0.5
    pairs = valid[1:] & valid[:-1]
    return {
        "seen": valid.sum(0),
        "hit_k": (cover_k & valid).sum(0),
        "hit_half": (cover_half & valid).sum(0),
        "flips": (pairs & (cover_k[1:] != cover_k[:-1])).sum(0),
        "pairs": pairs.sum(0),
        "best": [best[valid[:, j], j] for j in range(m)],
    }


def measure(datasets: dict[str, str], demos: range) -> dict:
    import viola_envs

    infos = {name: dataset_info(path) for name, path in datasets.items()}
    first = next(iter(infos.values()))
    for name, info in infos.items():
        for key in ("task", "variant", "image_size"):
            if info[key] != first[key]:
                raise SystemExit(
                    f"{name}: {key} {info[key]!r} differs from the first dataset's {first[key]!r}"
                )
    env = viola_envs.make_task(
        first["task"], first["variant"], camera_obs=False, image_size=first["image_size"]
    )
    env.reset(seed=0)  # robosuite sets up parts of the scene (e.g. visual settings) on the first reset
    names = env.env.box_instance_names
    files = {name: h5py.File(path, "r") for name, path in datasets.items()}
    acc = {
        name: {"seen": 0, "hit_k": 0, "hit_half": 0, "flips": 0, "pairs": 0, "best": [[] for _ in names]}
        for name in datasets
    }
    t0 = time.perf_counter()
    frames = 0
    try:
        ref = next(iter(files.values()))
        for d in demos:
            key = f"data/demo_{d}"
            if key not in ref:
                raise SystemExit(
                    f"demo_{d} is not in {next(iter(datasets.values()))} ({first['demos']} demos)"
                )
            states = ref[f"{key}/states"][:]
            for name, f in files.items():
                if f is not ref and not np.array_equal(f[f"{key}/states"][:], states):
                    raise SystemExit(
                        f"{name}: demo_{d} has other states than the first dataset's: not the same demos"
                    )
            gt, valid = ground_truth(env, states)
            gt, valid = gt[:, : len(names)], valid[:, : len(names)]
            frames += len(states)
            for name, f in files.items():
                c = coverage(f[f"{key}/obs/proposals"][:], gt, valid, infos[name]["k"])
                a = acc[name]
                for field in ("seen", "hit_k", "hit_half", "flips", "pairs"):
                    a[field] = a[field] + c[field]
                for j in range(len(names)):
                    a["best"][j].extend(c["best"][j].tolist())
    finally:
        for f in files.values():
            f.close()
        env.close()
    report = {
        "task": first["task"],
        "variant": first["variant"],
        "image_size": first["image_size"],
        "demos": f"{demos.start}:{demos.stop}:{demos.step}",
        "frames": frames,
        "seconds": round(time.perf_counter() - t0, 1),
        "datasets": {},
    }
    for name, a in acc.items():
        k = infos[name]["k"]
        rows = {}
        for j, inst in enumerate(names):
            if not a["seen"][j]:
                continue
            rows[inst] = {
                "visible_frames": int(a["seen"][j]),
                f"recall_at_{k}": round(float(a["hit_k"][j] / a["seen"][j]), 4),
                f"recall_at_{max(k // 2, 1)}": round(float(a["hit_half"][j] / a["seen"][j]), 4),
                "median_best_iou": round(float(np.median(a["best"][j])), 3),
                "flips_per_step": round(float(a["flips"][j] / max(a["pairs"][j], 1)), 4),
            }
        report["datasets"][name] = {"path": datasets[name], **infos[name], "instances": rows}
    return report


def markdown(report: dict) -> str:
    out = [
        f"# Proposal coverage of the stored demo proposals ({report['task']} / {report['variant']}, "
        f"{report['image_size']} px)",
        "",
        f"{report['frames']} frames (demos {report['demos']}, start:stop:step); ground truth re-rendered from the "
        "stored states. IoU >= 0.5. Flips: covered in one frame and not the next (or the reverse), per pair of "
        "consecutive frames where the instance is visible.",
        "",
    ]
    names = list(report["datasets"])
    instances = list(next(iter(report["datasets"].values()))["instances"])
    ks = {n: report["datasets"][n]["k"] for n in names}
    head = ["instance"]
    for n in names:
        k = ks[n]
        head += [f"{n} R@{k}", f"{n} R@{max(k // 2, 1)}", f"{n} med IoU", f"{n} flips/step"]
    out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for inst in instances:
        row = [inst]
        for n in names:
            r = report["datasets"][n]["instances"].get(inst)
            k = ks[n]
            if r is None:
                row += ["-"] * 4
                continue
            row += [
                f"{100 * r[f'recall_at_{k}']:.1f} %",
                f"{100 * r[f'recall_at_{max(k // 2, 1)}']:.1f} %",
                f"{r['median_best_iou']:.2f}",
                f"{r['flips_per_step']:.3f}",
            ]
        out.append("| " + " | ".join(row) + " |")
    out += ["", "Datasets:", ""]
    for n in names:
        d = report["datasets"][n]
        out.append(f"- {n}: `{d['path']}` (proposal_source {d['proposal_source']}, K = {d['k']})")
    m = report["machine"]
    out += ["", f"{machine_line(m)}; commit `{m['git_commit']}`."]
    if report.get("note"):
        out += ["", report["note"]]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("datasets", nargs="+", help="name=path of datasets with stored proposals (same demos)")
    p.add_argument("--demos", default="0:50:2", help="start:stop[:step] of the demo indices")
    p.add_argument("--note", default="", help="free text appended to the Markdown")
    p.add_argument("--out", required=True, help="path without suffix")
    a = p.parse_args(argv)
    datasets = {}
    for item in a.datasets:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"expected name=path, got {item!r}")
        if not Path(path).is_file():
            raise SystemExit(f"{name}: no such dataset file {path!r}")
        datasets[name] = path
    try:
        parts = [int(x) for x in a.demos.split(":")]
        demos = range(*parts) if len(parts) in (2, 3) else None
    except ValueError:
        demos = None
    if not demos:
        raise SystemExit(
            f"--demos must be start:stop or start:stop:step selecting at least one demo, got {a.demos!r}"
        )
    report = measure(datasets, demos)
    report["note"] = a.note
    report["machine"] = machine_info()  # where the scoring ran (the proposals were made with the datasets)
    out = Path(a.out)
    atomic_write_json(out.with_suffix(".json"), report)
    atomic_write_text(out.with_suffix(".md"), markdown(report))
    print(markdown(report))


if __name__ == "__main__":
    main()
