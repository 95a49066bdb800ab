"""The Python half of ``benchmarks/gpu_check.sh``: a CPU vs GPU forward pass, the check's training data, and
the summary JSON.

    python benchmarks/gpu_check.py forward --out OUT/forward_equality.json
    python benchmarks/gpu_check.py data --out OUT/sorting_synthetic.hdf5
    python benchmarks/gpu_check.py summary --dir OUT

``forward``: the ``paper`` preset's VIOLA actor (128 px, K 20, T 10) with random weights in eval mode, one
random (4, 10) batch; the GMM's parameters (means, scales, mixture logits) and the NLL of the batch's
actions on the CPU in fp32 against CUDA in fp32 (TF32 off) and under the bf16 autocast the hardware picks
(the trainer's and ``predict``'s precision on a GPU). The error of a tensor is max |GPU - CPU| / max(1, max
|CPU|); tolerances: fp32 ``FP32_TOL`` (the same arithmetic in another order and other kernels), bf16
``BF16_TOL`` (8 mantissa bits through the two ResNet trunks).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

FP32_TOL = 1e-3
BF16_TOL = 5e-2


def _batch(cfg, b: int = 4):
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from train_throughput import make_batch  # the throughput benchmark's random paper-size batch

    return make_batch(b, cfg.history, cfg.num_proposals, cfg.image_size, "cpu")


def _outputs(actor, batch, device: str) -> dict:
    import torch

    from viola_rl.objectives import ViolaBCLoss

    actor = actor.to(device).eval()
    with torch.no_grad():
        dist = actor.get_dist(batch.to(device).clone())
        nll = ViolaBCLoss(actor)(batch.to(device).clone())["loss_bc"]
    return {  # viola_rl.modules.GMM keeps its parameters
        "loc": dist.loc.float().cpu(),
        "scale": dist.scale.float().cpu(),
        "logits": dist.logits.float().cpu(),
        "nll": nll.float().cpu(),
    }


def forward_equality(out: Path) -> dict:
    """The CPU vs CUDA error of the GMM parameters and NLL, fp32 and bf16; written to ``out``."""
    import copy

    import torch

    from viola_rl.agents.presets import get_preset
    from viola_rl.modules import VIOLAConfig, make_viola_actor

    if not torch.cuda.is_available():
        raise SystemExit("forward equality needs a CUDA device")
    model = dict(get_preset("paper").model)
    torch.manual_seed(0)
    fp32 = make_viola_actor(VIOLAConfig(**model, cnn_autocast=False, action_dim=7))
    bf16 = copy.deepcopy(fp32)
    from viola_rl.modules.encoder import _CnnRunner  # the module that runs a trunk in its precision

    bf16_cfg_trunks = [m for m in bf16.modules() if isinstance(m, _CnnRunner)]
    for trunk in bf16_cfg_trunks:
        trunk.autocast = None  # the hardware decides: bf16 on CUDA
    batch = _batch(VIOLAConfig(**model))
    cpu = _outputs(copy.deepcopy(fp32), batch, "cpu")
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    cuda32 = _outputs(copy.deepcopy(fp32), batch, "cuda")
    cuda16 = _outputs(bf16, batch, "cuda")
    diffs = {
        name: {k: float((ref[k] - cpu[k]).abs().max() / cpu[k].abs().max().clamp_min(1.0)) for k in cpu}
        for name, ref in (("cuda_fp32", cuda32), ("cuda_bf16", cuda16))
    }
    result = {
        "gpu": torch.cuda.get_device_name(0),
        "error": diffs,
        "nll_cpu": float(cpu["nll"]),
        "tolerance": {"cuda_fp32": FP32_TOL, "cuda_bf16": BF16_TOL},
        "pass": {
            "cuda_fp32": max(diffs["cuda_fp32"].values()) <= FP32_TOL,
            "cuda_bf16": max(diffs["cuda_bf16"].values()) <= BF16_TOL,
        },
        "bf16_trunks": len(bf16_cfg_trunks),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    return result


def training_data(out: Path) -> Path:
    """A synthetic dataset of Sorting's shapes (64 px, 10 proposals, 4-D actions; the ``cpu`` preset's)."""
    from viola_rl.data.synthetic import write_synthetic

    out.parent.mkdir(parents=True, exist_ok=True)
    return write_synthetic(out, [80] * 20, image_size=64, num_proposals=10, action_dim=4, seed=0)


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def summary(folder: Path) -> dict:
    """Collect the step files of ``folder`` into ``gpu_check.json`` (and print it)."""
    import torch

    from viola_rl.hardware import machine_info

    steps = {}
    for line in (folder / "steps.tsv").read_text().splitlines():
        name, rc, seconds = line.split("\t")
        steps[name] = {"exit_code": int(rc), "wall_s": float(seconds)}
    tput = _read(folder / "train_throughput.json") or {}
    lat = _read(folder / "inference_latency.json") or {}
    train = _read(folder / "sorting_training.json")
    result = {
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "host": platform.node(),
        "steps": steps,
        "paper_train_throughput": {k: v for k, v in tput.items() if k.startswith("cuda_amp")},
        "closed_loop_latency": [
            {k: r.get(k) for k in ("preset", "device", "frames", "cached", "reencode")}
            for r in lat.get("runs", [])
        ],
        "sorting_training": train,
        "forward_equality": _read(folder / "forward_equality.json"),
        "machine": machine_info("cuda" if torch.cuda.is_available() else "cpu"),
    }
    (folder / "gpu_check.json").write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=2))
    return result


def training_report(run: Path, out: Path, wall_s: float) -> dict:
    """The short training's loss curve and speed from its ``last.pt``."""
    import torch

    state = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    loss = state["curve"]["loss"]
    result = {
        "steps": state["step"],
        "world_size": state.get("world_size"),
        "first_10_loss": sum(loss[:10]) / 10,
        "last_10_loss": sum(loss[-10:]) / 10,
        "selection_loss": state["curve"]["ckpt_loss"],
        "wall_s": wall_s,
        "learned": sum(loss[-10:]) < sum(loss[:10]),
    }
    out.write_text(json.dumps(result, indent=2))
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["forward", "data", "summary", "training"])
    p.add_argument("--out", type=Path)
    p.add_argument("--dir", type=Path)
    p.add_argument("--run", type=Path)
    p.add_argument("--wall", type=float, default=float("nan"))
    args = p.parse_args(argv)
    if args.what == "forward":
        print(json.dumps(forward_equality(args.out), indent=2))
    elif args.what == "data":
        print(training_data(args.out))
    elif args.what == "training":
        print(json.dumps(training_report(args.run, args.out, args.wall), indent=2))
    else:
        summary(args.dir)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
