"""Closed-loop inference latency of VIOLA, batch 1: cached per-frame tokens vs re-encoding the window.

One closed-loop step = proposals on the new agentview frame (the shipped sim RPN) + encoding + transformer +
sampling the GMM. "cached" is ``VIOLA.predict`` (the new frame's CNNs only, the last ``history`` token sets
kept); "re-encode" runs the full actor over the last ``history`` frames every step (their proposals kept),
as a policy without a cache would. Both run in the same process on the same frames, alternating per step.

    python benchmarks/inference_latency.py                  # paper (128 px, K 20, T 10) and cpu presets
    python benchmarks/inference_latency.py --steps 100 --threads 2
    python benchmarks/inference_latency.py --presets paper --device cuda --out $OUT   # on a GPU
    python benchmarks/inference_latency.py --presets cpu --threads 1 --precision fp32 --native-conv-baseline

``--precision fp32`` runs the path of a CPU without bf16 kernels on any CPU. ``--native-conv-baseline`` also
times the cached step with the acting copies' convolutions on torch's own dispatch
(:class:`viola_rl.fusion.OneDNNConv2d` switched off), interleaved with the default, in the same process.

Writes ``results/inference_latency.json`` and ``results/inference_latency.md``. Weights are random (latency
does not depend on them). The machine's load average is recorded: other processes inflate the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from viola_rl.agents.presets import get_preset
from viola_rl.agents.viola import VIOLA
from viola_rl.atomic import atomic_write_json, atomic_write_text
from viola_rl.fusion import OneDNNConv2d
from viola_rl.hardware import PRECISIONS, load_average, machine_info, machine_line

TARGET_MS = 25.0
OBS_KEYS = ("agentview_image", "robot0_eye_in_hand_image", "robot0_joint_pos", "robot0_gripper_qpos")


def random_frames(image_size: int, n: int) -> list[dict[str, np.ndarray]]:
    """``n`` random observations of Sorting's shapes (where no renderer is available)."""
    rng = np.random.default_rng(0)
    img = lambda: rng.integers(0, 256, (3, image_size, image_size), dtype=np.uint8)  # noqa: E731
    return [
        {
            "agentview_image": img(),
            "robot0_eye_in_hand_image": img(),
            "robot0_joint_pos": rng.normal(size=7).astype(np.float32),
            "robot0_gripper_qpos": rng.normal(size=2).astype(np.float32),
        }  # fmt: skip
        for _ in range(n)
    ]


def sim_frames(image_size: int, n: int) -> list[dict[str, np.ndarray]]:
    """``n`` consecutive Sorting observations (random-action rollout), CHW uint8 images."""
    import viola_envs

    env = viola_envs.make_task("sorting", image_size=image_size)
    obs = env.reset(seed=0)
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(n):
        frames.append(
            {k: (obs[k].transpose(2, 0, 1).copy() if obs[k].ndim == 3 else obs[k]) for k in OBS_KEYS}
        )
        obs, *_ = env.step(rng.uniform(-0.3, 0.3, env.action_dim))
    env.close()
    return frames


def proposal_module(k: int, image_size: int):
    """The agent's default proposal stage: the shipped RPN (frames upsampled to its training size)."""
    from viola_rl.proposals.base import ProposalModule
    from viola_rl.proposals.rpn import RPN_IMAGE_SIZE, pretrained_proposals

    source = "shipped sim RPN"
    if image_size < RPN_IMAGE_SIZE:
        source += f", frames upsampled to {RPN_IMAGE_SIZE} px"
    return ProposalModule(pretrained_proposals(image_size, k)), source


def measure(
    preset: str,
    steps: int,
    warmup: int,
    device: str = "cpu",
    frames_from: str = "sim",
    precision: str = "auto",
    native_conv_baseline: bool = False,
) -> dict:
    cfg = dataclasses.replace(get_preset(preset, device=device), precision=precision)
    torch.manual_seed(0)
    agent = VIOLA("sorting", None, cfg, logger=None, action_dim=4)
    net = agent.policy_config
    module, source = proposal_module(net.num_proposals, net.image_size)
    agent.proposal_module = module.to(agent.device)
    make_frames = sim_frames if frames_from == "sim" else random_frames
    frames = make_frames(net.image_size, min(steps + warmup, 60))
    t = net.history
    cached, full, prep, native = [], [], [], []
    window: list[TensorDict] = []
    with torch.no_grad():
        for i in range(steps + warmup):
            obs = frames[i % len(frames)]
            # cached path: VIOLA.predict (proposals + new frame's encoder + transformer + sample)
            t0 = time.perf_counter()
            agent.predict(obs, episode_start=i == 0)  # returns numpy actions: synchronised on CUDA
            dt_cached = time.perf_counter() - t0
            if native_conv_baseline:  # the same step with torch's own convolution dispatch
                OneDNNConv2d.enabled = False
                try:
                    t0 = time.perf_counter()
                    agent.predict(obs, episode_start=False)
                    dt_native = time.perf_counter() - t0
                finally:
                    OneDNNConv2d.enabled = True
            # re-encode path: proposals on the new frame, then the full actor over the last T frames
            t0 = time.perf_counter()
            td = agent.prepare_observation(obs)  # runs the proposal module
            dt_prep = time.perf_counter() - t0
            window = (window + [td])[-t:]
            pad = [window[0]] * (t - len(window))
            batch = torch.stack(pad + window, dim=1)  # (1, T)
            batch["mask"] = torch.arange(t)[None] >= len(pad)
            agent.action_distribution(batch).sample()[:, -1].cpu()
            dt_full = time.perf_counter() - t0
            if i >= warmup:
                cached.append(dt_cached * 1e3)
                full.append(dt_full * 1e3)
                prep.append(dt_prep * 1e3)
                if native_conv_baseline:
                    native.append(dt_native * 1e3)
    stats = {}
    series = [("cached", cached), ("reencode", full), ("observation_and_proposals", prep)]
    for name, xs in series + ([("cached_native_conv", native)] if native_conv_baseline else []):
        stats[name] = {
            "median_ms": statistics.median(xs),
            "p90_ms": float(np.percentile(xs, 90)),
            "mean_ms": statistics.fmean(xs),
        }
    return {
        "preset": preset,
        "device": str(agent.device),
        "precision": precision,
        "frames": frames_from,
        "image_size": net.image_size,
        "num_proposals": net.num_proposals,
        "history": net.history,
        "steps": steps,
        "proposals": source,
        **stats,
        "speedup_median": stats["reencode"]["median_ms"] / stats["cached"]["median_ms"],
        "meets_target": stats["cached"]["median_ms"] <= TARGET_MS,
    }


def write_markdown(result: dict, path: Path) -> None:
    lines = [
        f"# Closed-loop inference latency (batch 1, {result['runs'][0].get('device', 'cpu')})",
        "",
        f"One step = proposals on the new frame + encoding + transformer + GMM sample. Target: median <= "
        f"{TARGET_MS:.0f} ms. Torch threads: {result['threads']}; load average at start: "
        f"{result['load_average']}. Command: `{result['command']}`.",
        "",
        "| preset | image | K | T | cached median (p90) ms | of which observation + proposals | re-encode median "
        "(p90) ms | speed-up | <= target |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["runs"]:
        lines.append(
            f"| {r['preset']} | {r['image_size']} | {r['num_proposals']} | {r['history']} | "
            f"{r['cached']['median_ms']:.1f} ({r['cached']['p90_ms']:.1f}) | "
            f"{r['observation_and_proposals']['median_ms']:.1f} | "
            f"{r['reencode']['median_ms']:.1f} ({r['reencode']['p90_ms']:.1f}) | {r['speedup_median']:.1f}x | "
            f"{'yes' if r['meets_target'] else 'no'} |"
        )
    native = [r for r in result["runs"] if "cached_native_conv" in r]
    if native:
        lines += [
            "",
            "Cached step, the acting copies' convolutions on oneDNN (the default) against torch's own dispatch "
            "(`OneDNNConv2d.enabled = False`), interleaved step by step:",
            "",
            "| preset | precision | oneDNN median (p90) ms | torch's dispatch median (p90) ms | ratio |",
            "|---|---|---|---|---|",
        ]
        for r in native:
            a, b = r["cached"], r["cached_native_conv"]
            lines.append(
                f"| {r['preset']} | {r['precision']} | {a['median_ms']:.1f} ({a['p90_ms']:.1f}) | "
                f"{b['median_ms']:.1f} ({b['p90_ms']:.1f}) | {b['median_ms'] / a['median_ms']:.2f}x |"
            )
    lines += [""] + [f"Proposals ({r['preset']}): {r['proposals']}." for r in result["runs"]]
    m = result.get("machine")
    if m:
        lines += [
            "",
            f"{machine_line(m)} (so the CNN trunks ran "
            f"{'under bf16 autocast' if m['bf16_autocast'] else 'in fp32, channels-last'}); "
            f"commit `{m['git_commit']}`; "
            f"load average at the end {', '.join(f'{x:.1f}' for x in m['load_average'])}.",
        ]
    lines += [""]
    atomic_write_text(path, "\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["paper", "cpu"])
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="results")
    p.add_argument("--device", default="cpu", help="torch device of the policy and the proposals (cpu, cuda)")
    p.add_argument("--frames", default="sim", choices=["sim", "random"],
                   help="Sorting frames from the simulator, or random ones of the same shapes (no renderer)")  # fmt: skip
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="the presets' precision (fp32: the path of a CPU without bf16 kernels, on any CPU)")  # fmt: skip
    p.add_argument("--native-conv-baseline", action="store_true",
                   help="also time the cached step with the convolutions on torch's own dispatch")  # fmt: skip
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    result = {
        "command": " ".join(
            ["python benchmarks/inference_latency.py", *(sys.argv[1:] if argv is None else argv)]
        ),
        "threads": args.threads,
        "load_average": load_average(),
        "target_ms": TARGET_MS,
        "runs": [
            measure(
                name,
                args.steps,
                args.warmup,
                args.device,
                args.frames,
                args.precision,
                args.native_conv_baseline,
            )
            for name in args.presets
        ],
    }
    result["machine"] = machine_info(args.device, args.precision)
    out = Path(args.out)
    atomic_write_json(out / "inference_latency.json", result)
    write_markdown(result, out / "inference_latency.md")
    for r in result["runs"]:
        print(
            f"{r['preset']}: cached {r['cached']['median_ms']:.1f} ms, re-encode {r['reencode']['median_ms']:.1f} ms "
            f"(median; {r['speedup_median']:.1f}x)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
