"""Proposal latency of the shipped sim RPN on this CPU: one 128x128 frame at batch 1, and batched frames/s.

Run: ``python benchmarks/proposal_latency.py`` -> results/proposal_latency.json and .md.
Includes the whole proposal call (uint8 -> float, backbone, RPN, filtering, padding to K = 20).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from viola_rl.atomic import atomic_write_text
from viola_rl.hardware import machine_info, machine_line
from viola_rl.proposals import load_pretrained_rpn


def _times(fn, n: int, warmup: int = 5) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return sorted(out)


def measure(threads: int, repeats: int, batch: int, size: int) -> dict:
    torch.set_num_threads(threads)
    model = load_pretrained_rpn()
    one = torch.randint(
        0, 256, (1, 3, size, size), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    many = torch.randint(
        0, 256, (batch, 3, size, size), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    t1 = _times(lambda: model(one), repeats)
    tb = _times(lambda: model(many), max(repeats // 10, 5), warmup=2)
    return dict(
        threads=threads,
        batch1_median_ms=1000 * t1[len(t1) // 2],
        batch1_p10_ms=1000 * t1[len(t1) // 10],
        batch1_p90_ms=1000 * t1[(9 * len(t1)) // 10],
        batched_batch_size=batch,
        batched_frames_per_s=batch / tb[len(tb) // 2],
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=100)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--out", default="results")
    args = p.parse_args()
    rows = [measure(t, args.repeats, args.batch, args.size) for t in args.threads]
    meta = dict(
        image_size=args.size,
        k=20,
        load_avg_1min=os.getloadavg()[0],
        command="python benchmarks/proposal_latency.py",
    )
    machine = machine_info("cpu", "fp32")  # the proposal call runs in fp32, no autocast
    out = Path(args.out)
    md = [
        "# Proposal latency (sim RPN, K = 20, whole call incl. filtering)",
        "",
        f"{machine_line(machine)}; commit `{machine['git_commit']}`. 1-min load average at the end "
        f"{meta['load_avg_1min']:.1f} (shared machine).",
        "",
        f"| torch threads | batch 1 median ms | p10 | p90 | batched frames/s (batch {args.batch}) |",
        "|---|---|---|---|---|",
    ]
    md += [
        f"| {r['threads']} | {r['batch1_median_ms']:.2f} | {r['batch1_p10_ms']:.2f} | {r['batch1_p90_ms']:.2f} | "
        f"{r['batched_frames_per_s']:.0f} |"
        for r in rows
    ]
    for name, text in (
        ("proposal_latency.json", json.dumps(dict(meta=meta, rows=rows, machine=machine), indent=2)),
        ("proposal_latency.md", "\n".join(md) + "\n"),
    ):
        atomic_write_text(out / name, text)
    print("\n".join(md))


if __name__ == "__main__":
    main()
