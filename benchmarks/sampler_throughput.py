"""Sampler throughput: batches/s of (B=16, T=10) windows with both 128x128 images and augmentations.

Builds a synthetic robomimic-layout dataset of realistic size (default 100 demos x 300 steps, about
2.9 GB of images) in a scratch folder, loads it into a memory-mapped TorchRL storage and times
``SequenceDataset.sample()`` + ``make_augmentation()`` (shift + random erasing + box noise). The target is
>= 5 batches/s, i.e. >= 10x faster than one CPU training step (about 2 s: an assumed typical CPU
training step, not measured here).

    python benchmarks/sampler_throughput.py [--demos 100] [--steps 300] [--batches 50]

Writes results/sampler_throughput.json and results/sampler_throughput.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import torch

from viola_rl.atomic import atomic_write_text
from viola_rl.data.augment import make_augmentation
from viola_rl.data.sampler import SequenceDataset
from viola_rl.data.synthetic import write_synthetic
from viola_rl.hardware import machine_info, machine_line

TARGET_BATCHES_PER_S = 5.0
STEP_S = 2.0  # assumed typical CPU training step (s), not measured here


def _time(ds: SequenceDataset, n: int, prefetch: int = 0) -> float:
    for _ in ds.iter_batches(3):  # warm-up (page cache, lazy init)
        pass
    t0 = time.perf_counter()
    for batch in ds.iter_batches(n, prefetch=prefetch):
        assert batch.shape == (ds.batch_size, ds.seq_len)
    return n / (time.perf_counter() - t0)


def _measure(a: argparse.Namespace) -> dict:
    scratch = Path(tempfile.mkdtemp(prefix="sampler_bench_", dir=a.scratch))
    try:
        t0 = time.perf_counter()
        path = write_synthetic(
            scratch / "bench.hdf5", [a.steps] * a.demos, image_size=a.image_size, num_proposals=20
        )
        write_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        ds = SequenceDataset(
            path,
            [
                "agentview_image",
                "robot0_eye_in_hand_image",
                "robot0_joint_pos",
                "robot0_gripper_qpos",
                "proposals",
            ],
            batch_size=16,
            seq_len=10,
            storage="memmap",
            scratch_dir=scratch,
            transform=make_augmentation(random_erasing=True, box_noise="uniform", seed=0),
            seed=0,
        )
        load_s = time.perf_counter() - t0
        with_aug = _time(ds, a.batches)
        with_prefetch = _time(ds, a.batches, prefetch=4)
        ds.transform = None
        no_aug = _time(ds, a.batches)
        ds.close()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return {
        "dataset": {
            "demos": a.demos,
            "steps_per_demo": a.steps,
            "image_size": a.image_size,
            "storage": "memmap",
        },
        "batch": {"B": 16, "T": 10, "cameras": 2, "proposals": 20},
        "torch_threads": a.threads,
        "write_dataset_s": round(write_s, 1),
        "load_into_memmap_s": round(load_s, 1),
        "batches_per_s_no_aug": round(no_aug, 2),
        "batches_per_s_aug": round(with_aug, 2),
        "batches_per_s_aug_prefetch4": round(with_prefetch, 2),
        "target_batches_per_s": TARGET_BATCHES_PER_S,
        "speedup_vs_cpu_train_step": round(with_aug * STEP_S, 1),
        "meets_target": with_aug >= TARGET_BATCHES_PER_S,
        "load_average_1min": round(os.getloadavg()[0], 1),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--batches", type=int, default=50)
    p.add_argument("--threads", type=int, default=1, help="torch threads (the machine is shared)")
    p.add_argument(
        "--scratch", default=None, help="folder for the dataset and the memmap (default: a temp dir)"
    )
    p.add_argument("--out", default="results")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    result = {**_measure(a), "machine": machine_info()}
    out = Path(a.out)
    for name, text in (
        ("sampler_throughput.json", json.dumps(result, indent=2) + "\n"),
        ("sampler_throughput.md", _markdown(result)),
    ):
        atomic_write_text(out / name, text)
    print(json.dumps(result, indent=2))  # a script: printing the result is its output


def _markdown(r: dict) -> str:
    d = r["dataset"]
    return (
        "# Sampler throughput\n\n"
        f"Synthetic dataset: {d['demos']} demos x {d['steps_per_demo']} steps, two {d['image_size']}x"
        f"{d['image_size']} cameras, 20 proposals, LazyMemmapStorage; batch B=16, T=10; "
        f"{r['torch_threads']} torch thread(s), 1-min load average {r['load_average_1min']} "
        "(shared machine).\n\n"
        "| setting | batches/s |\n|---|---|\n"
        f"| sample only | {r['batches_per_s_no_aug']} |\n"
        f"| sample + shift + erasing + box noise | {r['batches_per_s_aug']} |\n"
        f"| same, prefetch 4 (background thread) | {r['batches_per_s_aug_prefetch4']} |\n\n"
        f"Target >= {r['target_batches_per_s']} batches/s (10x one ~2 s CPU training step): "
        f"{'met' if r['meets_target'] else 'NOT met'} ({r['speedup_vs_cpu_train_step']}x).\n"
        f"Writing the HDF5 took {r['write_dataset_s']} s, loading it into the memmap "
        f"{r['load_into_memmap_s']} s.\n\n"
        f"{machine_line(r['machine'])}; commit `{r['machine']['git_commit']}`.\n"
    )


if __name__ == "__main__":
    main()
