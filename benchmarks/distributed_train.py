"""Training step time of VIOLA with 1 and 2 data-parallel ranks (torchrun, gloo) at the same global batch.

Each configuration is one ``torchrun --standalone --nproc_per_node N`` job of this script in ``--worker``
mode: a VIOLA agent of the ``cpu`` preset (64 px, K 10, T 5, global batch 16) on a synthetic dataset of
Sorting's shapes (4-D actions, 64 px images, 10 proposals), ``--warmup`` steps dropped, then ``--steps``
timed optimiser steps (rank 0's wall time from one step's end to the next: sampling, forward, backward with
DDP's gradient all-reduce, AdamW). Configurations: 1 rank x 1 thread, 1 rank x 2 threads, 2 ranks x 1
thread (the same 2 cores). The load average is recorded before and after each job: on a shared machine
other processes inflate the numbers.

    python benchmarks/distributed_train.py                       # the cpu preset, 6 timed steps
    python benchmarks/distributed_train.py --steps 10 --warmup 2 --preset quick

Writes ``results/distributed_train.json`` and ``.md`` (``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONFIGS = ((1, 1), (1, 2), (2, 1))  # (ranks, torch threads per rank)


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def worker(args: argparse.Namespace) -> None:
    """One rank of a timing job; rank 0 writes the step times to ``args.result``."""
    import torch

    from viola_rl.agents.viola import VIOLA

    torch.set_num_threads(args.threads)
    total = args.warmup + args.steps + 1  # the last step also runs the selection pass: not timed
    agent = VIOLA(None, args.dataset, args.preset, logger=None, log_dir=args.log_dir, exp_name="bench",
                  total_steps=total, checkpoint_every=total, checkpoint_batches=1, device="cpu")  # fmt: skip
    stamps: list[float] = []
    start = time.perf_counter()
    agent.learn(
        progress_bar=False, callback=lambda trainer, metrics: stamps.append(time.perf_counter()) or None
    )
    if agent.trainer.is_main:
        times = [b - a for a, b in zip([start, *stamps[:-1]], stamps[:-1])]
        result = {"step_s": times[args.warmup :], "batch_size": agent.config.batch_size,
                  "per_rank_batch": agent.config.batch_size // agent.trainer.world_size}  # fmt: skip
        Path(args.result).write_text(json.dumps(result))


def run_config(args: argparse.Namespace, ranks: int, threads: int, data: Path, tmp: Path) -> dict:
    result = tmp / f"r{ranks}_t{threads}.json"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks),
        __file__, "--worker", "--dataset", str(data), "--preset", args.preset, "--threads", str(threads),
        "--steps", str(args.steps), "--warmup", str(args.warmup), "--log-dir", str(tmp / f"runs{ranks}{threads}"),
        "--result", str(result),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    load_before = _load()
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    out = json.loads(result.read_text())
    med = statistics.median(out["step_s"])
    return {
        "ranks": ranks, "threads_per_rank": threads, **out, "median_step_s": med,
        "windows_per_s": out["batch_size"] / med, "job_wall_s": time.perf_counter() - t0,
        "load_before": load_before, "load_after": _load(),
    }  # fmt: skip


def write_markdown(res: dict, path: Path) -> None:
    from viola_rl.atomic import atomic_write_text
    from viola_rl.hardware import machine_line

    m = res["machine"]
    lines = [
        f"# Data-parallel training step time ({res['preset']} preset, global batch {res['batch_size']})",
        "",
        f"VIOLA `{res['preset']}` preset on synthetic Sorting-shaped data, torchrun + gloo on this CPU; "
        f"{res['steps']} timed steps after {res['warmup']} warm-up steps, rank 0's wall time per step. "
        f"Command: `{res['command']}`.",
        "",
        "| ranks x threads | per-rank batch | median s/step | windows/s | load before -> after |",
        "|---|---|---|---|---|",
    ]
    for r in res["runs"]:
        lines.append(
            f"| {r['ranks']} x {r['threads_per_rank']} | {r['per_rank_batch']} | {r['median_step_s']:.3f} | "
            f"{r['windows_per_s']:.1f} | {r['load_before'][0]:.1f} -> {r['load_after'][0]:.1f} |"
        )
    lines += [
        "",
        f"{machine_line(m)}; commit `{m['git_commit']}`.",
        "",
        f"**Contaminated timings**: {res['caveat']}",
        "",
    ]
    atomic_write_text(path, "\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu", choices=["paper", "cpu", "quick"])
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--out", default="results/distributed_train")
    p.add_argument("--caveat", default="a long training job (nice 10) and other work shared the 2 cores "
                   "while this ran; the load averages in the table say how much. Under such contention the "
                   "scheduler shares the cores per runnable thread, so the CPU time a job gets depends on its "
                   "number of processes, and the ratio of the rows is not what an idle machine gives (there "
                   "at most 2x from 2 cores, less the gradient all-reduce and BatchNorm's synchronisation); "
                   "2 OpenMP threads of one rank spin-wait against the other processes.")  # fmt: skip
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    for name in ("--dataset", "--log-dir", "--result"):
        p.add_argument(name, help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker(args)
        return 0
    from viola_rl.agents.presets import get_preset
    from viola_rl.atomic import atomic_write_json
    from viola_rl.data.synthetic import write_synthetic
    from viola_rl.hardware import machine_info

    cfg = get_preset(args.preset)
    size, k = cfg.policy_setting("image_size"), cfg.policy_setting("num_proposals")
    with tempfile.TemporaryDirectory(prefix="viola_ddp_bench_") as tmp:
        data = write_synthetic(Path(tmp) / "data.hdf5", [60] * 12, image_size=size, num_proposals=k, seed=0)
        runs = [run_config(args, n, t, data, Path(tmp)) for n, t in CONFIGS]
    res = {
        "command": " ".join(["python benchmarks/distributed_train.py", *(sys.argv[1:] if argv is None else argv)]),
        "preset": args.preset, "batch_size": cfg.batch_size, "steps": args.steps, "warmup": args.warmup,
        "image_size": size, "num_proposals": k, "history": cfg.policy_setting("history"),
        "caveat": args.caveat, "runs": runs, "machine": machine_info(),
    }  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out.with_suffix(".json"), res)
    write_markdown(res, out.with_suffix(".md"))
    for r in runs:
        print(f"{r['ranks']} rank(s) x {r['threads_per_rank']} thread(s): {r['median_step_s']:.3f} s/step")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
