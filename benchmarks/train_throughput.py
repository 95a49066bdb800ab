"""Training throughput of VIOLA at the paper's size: ours vs naive, in the same run.

ours  = channels_last + bf16 autocast for the CNNs + one grid_sample ROI Align (transformer fp32);
naive = NCHW fp32 CNNs + torchvision.ops.roi_align.
Batch 16 x T 10, K 20 proposals, 128 x 128 images, full VIOLA actor (4-layer transformer, MLP 1024x2, GMM),
one AdamW step per iteration. Predictions/s = B * T / step time. Also the batch-1 closed-loop latency of the
cached path (one new frame through the CNNs + the transformer over the 10-step window).
On CUDA (if available): bf16 AMP, batch 16 and 64.

    python benchmarks/train_throughput.py --threads 2 --iters 3
    python benchmarks/train_throughput.py --cuda-only --iters 20 --out $OUT/train_throughput   # a GPU check
Writes results/train_throughput.json and .md (atomically).
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from viola_rl.atomic import atomic_write_json, atomic_write_text
from viola_rl.hardware import machine_info, machine_line
from viola_rl.modules import ObjectCentricEncoder, VIOLAConfig, find_module, make_viola_actor
from viola_rl.objectives import ViolaBCLoss

log = logging.getLogger("train_throughput")


def make_batch(b: int, t: int, k: int, size: int, device: str) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(b, t, k, 2, generator=g) * (size * 0.7)
    wh = torch.rand(b, t, k, 2, generator=g) * (size * 0.3) + 4
    return TensorDict(
        {
            "agentview_image": torch.randint(0, 256, (b, t, 3, size, size), dtype=torch.uint8, generator=g),
            "robot0_eye_in_hand_image": torch.randint(
                0, 256, (b, t, 3, size, size), dtype=torch.uint8, generator=g
            ),
            "robot0_joint_pos": torch.randn(b, t, 7, generator=g),
            "robot0_gripper_qpos": torch.randn(b, t, 2, generator=g),
            "proposals": torch.cat([xy, xy + wh], -1),
            "action": torch.rand(b, t, 7, generator=g) * 2 - 1,
            "mask": torch.ones(b, t, dtype=torch.bool),
        },
        [b, t],
    ).to(device)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _trainer(cfg: VIOLAConfig, device: str):
    torch.manual_seed(7)
    actor = make_viola_actor(cfg).to(device)
    loss_fn = ViolaBCLoss(actor)
    opt = torch.optim.AdamW(actor.parameters(), lr=1e-4, weight_decay=1e-4)
    return actor, loss_fn, opt


def _train_step(trainer, batch: TensorDict, device: str, amp: bool) -> float:
    actor, loss_fn, opt = trainer
    _sync(device)
    t0 = time.perf_counter()
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
        loss = loss_fn(batch.clone())["loss_bc"]
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(actor.parameters(), 10.0)
    opt.step()
    _sync(device)
    return time.perf_counter() - t0


def time_training(
    cfgs: dict[str, VIOLAConfig], batch: TensorDict, iters: int, device: str, amp: bool = False
) -> dict[str, list[float]]:
    """Seconds per training step for each config; steps are interleaved so that both variants see the same
    load on a shared machine. The first step of each is a warm-up and is dropped."""
    trainers = {name: _trainer(cfg, device) for name, cfg in cfgs.items()}
    times: dict[str, list[float]] = {name: [] for name in cfgs}
    for i in range(iters + 1):
        for name, trainer in trainers.items():
            dt = _train_step(trainer, batch, device, amp)
            if i > 0:
                times[name].append(dt)
    return times


@torch.no_grad()
def cached_latency(cfg: VIOLAConfig, iters: int) -> dict[str, float]:
    """Median ms of one closed-loop step (batch 1): encode the new frame, shift the window, aggregate."""
    actor = make_viola_actor(cfg).eval()
    enc = find_module(actor, ObjectCentricEncoder)
    frame = make_batch(1, 1, cfg.num_proposals, cfg.image_size, "cpu")[:, 0].exclude("action", "mask")
    window = enc.encode_frames(make_batch(1, cfg.history, cfg.num_proposals, cfg.image_size, "cpu"))
    enc_t, agg_t = [], []
    for _ in range(iters + 2):
        t0 = time.perf_counter()
        new = enc.encode_frames(frame)  # (1, N, D)
        t1 = time.perf_counter()
        window = torch.cat([window[:, 1:], new[:, None]], dim=1)
        enc.aggregate(window)
        enc_t.append(t1 - t0)
        agg_t.append(time.perf_counter() - t1)
    enc_ms, agg_ms = 1000 * statistics.median(enc_t[2:]), 1000 * statistics.median(agg_t[2:])
    return {"total_ms": enc_ms + agg_ms, "encode_frame_ms": enc_ms, "aggregate_ms": agg_ms}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--out", type=Path, default=Path("results/train_throughput"))
    p.add_argument("--cuda-only", action="store_true", help="only the CUDA measurements (needs a GPU)")
    args = p.parse_args()
    if args.cuda_only and not torch.cuda.is_available():
        raise SystemExit("--cuda-only needs a CUDA device; torch.cuda.is_available() is False")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    b, t, k, size = args.batch, 10, 20, 128
    batch = make_batch(b, t, k, size, "cpu")
    res: dict = {"batch": b, "T": t, "K": k, "image_size": size, "threads": args.threads, "iters": args.iters}
    variants = {
        "ours": VIOLAConfig(),
        "naive": VIOLAConfig(channels_last=False, cnn_autocast=False, roi_impl="torchvision"),
    }
    if not args.cuda_only:
        for name, times in time_training(variants, batch, args.iters, "cpu").items():
            med = statistics.median(times)
            res[f"cpu_{name}"] = {"step_s": med, "predictions_per_s": b * t / med, "times": times}
            log.info("cpu %s: %.2f s/step, %.1f predictions/s", name, med, b * t / med)
        res["speedup"] = res["cpu_naive"]["step_s"] / res["cpu_ours"]["step_s"]
        res["cached_step_batch1"] = cached_latency(VIOLAConfig(), 10)
        log.info("speed-up %.2fx; cached step %s", res["speedup"], res["cached_step_batch1"])
    if torch.cuda.is_available():
        for bb in (16, 64):
            cfg = VIOLAConfig(cnn_autocast=False)  # the whole step under CUDA AMP instead
            cuda_batch = make_batch(bb, t, k, size, "cuda")
            times = time_training({"ours": cfg}, cuda_batch, args.iters, "cuda", amp=True)["ours"]
            med = statistics.median(times)
            res[f"cuda_amp_b{bb}"] = {"step_s": med, "predictions_per_s": bb * t / med}
            log.info("cuda bf16 batch %d: %.4f s/step, %.1f predictions/s", bb, med, bb * t / med)
        res["cuda_device"] = torch.cuda.get_device_name()
    # the device of the last rows (CUDA AMP where there is a GPU); cpu_autocast_dtype says what the CPU rows got
    res["machine"] = machine_info("cuda" if torch.cuda.is_available() else "cpu")
    atomic_write_json(args.out.with_suffix(".json"), res)
    lines = [
        f"# VIOLA training throughput (batch {b} x T {t}, K {k}, {size} px, {args.threads} CPU threads)",
        "",
        "| variant | s/step | predictions/s |",
        "|---|---|---|",
    ]
    for key, val in res.items():
        if isinstance(val, dict) and "step_s" in val:
            lines.append(f"| {key} | {val['step_s']:.3f} | {val['predictions_per_s']:.1f} |")
    if "speedup" in res:
        lines += ["", f"Speed-up ours/naive (CPU): {res['speedup']:.2f}x", ""]
        lat = res["cached_step_batch1"]
        lines.append(
            f"Cached closed-loop step, batch 1: {lat['total_ms']:.1f} ms "
            f"(new frame CNNs + tokens {lat['encode_frame_ms']:.1f} ms, transformer over the window "
            f"{lat['aggregate_ms']:.1f} ms)"
        )
    if "cuda_device" in res:
        lines += ["", f"GPU: {res['cuda_device']} (bf16 autocast over the whole step)"]
    lines.append(f"Load average at the end: {os.getloadavg()[0]:.1f} (shared CPU)")
    lines += ["", f"{machine_line(res['machine'])}; commit `{res['machine']['git_commit']}`."]
    atomic_write_text(args.out.with_suffix(".md"), "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
