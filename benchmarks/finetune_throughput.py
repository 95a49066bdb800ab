"""Online fine-tuning throughput: env steps/s of `OnlineFinetuner.learn` (collection + updates), per method.

    MUJOCO_GL=egl python benchmarks/finetune_throughput.py --checkpoint outputs/bc_sorting/cpu/model.pt \
        --dataset outputs/bc_sorting/cpu/sorting_64px_50demos_noise0.05.hdf5 --frames 1200

For each method (IBRL, filtered BC, AWR) a fresh `OnlineFinetuner` starts from the same BC checkpoint with the
library's defaults (2 collector workers, 100 frames per batch, update-to-data ratio 0.5, batch 256) and
learns for ``--frames`` env steps on Sorting Canonical. Reported: wall seconds of ``learn`` (collector start
and demo loading timed separately), env frames/s, optimiser updates/s, episodes finished. Writes
``results/finetune_throughput.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from viola_rl.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from viola_rl.hardware import machine_info, machine_line  # noqa: E402


def run(checkpoint: str, dataset: str, method: str, frames: int, horizon: int) -> dict:
    from viola_rl.agents.online import OnlineFinetuner
    from viola_rl.agents.viola import VIOLA

    t0 = time.perf_counter()
    bc = VIOLA.load(checkpoint)
    agent = OnlineFinetuner(bc, "sorting", dataset, method=method, horizon=horizon)
    agent.load_demos()
    setup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    agent.learn(frames, progress_bar=False)
    learn_s = time.perf_counter() - t0
    return {
        "method": method,
        "frames": int(agent.frames),
        "updates": int(agent.updates),
        "episodes": int(agent.episodes),
        "setup_s": round(setup_s, 1),
        "learn_s": round(learn_s, 1),
        "frames_per_s": round(agent.frames / learn_s, 2),
        "updates_per_s": round(agent.updates / learn_s, 2),
        "workers": agent.config.num_workers,
        "utd": agent.config.utd,
        "batch_size": agent.config.batch_size,
        "device": str(bc.device),
        "precision": bc.config.precision,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--dataset", required=True)
    p.add_argument("--frames", type=int, default=1200)
    p.add_argument("--horizon", type=int, default=600)
    p.add_argument("--methods", default="ibrl,filtered_bc,awr")
    p.add_argument("--out", default="results/finetune_throughput")
    p.add_argument("--note", default="", help="free text appended to the Markdown (machine load, context)")
    a = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cases = [run(a.checkpoint, a.dataset, m, a.frames, a.horizon) for m in a.methods.split(",")]
    res = {
        "command": "python benchmarks/finetune_throughput.py "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if k not in ("out", "note")),
        "machine": machine_info(cases[0]["device"], cases[0]["precision"]),
        "cases": cases,
    }
    out = Path(a.out)
    atomic_write_json(out.with_suffix(".json"), res)
    rows = "\n".join(
        f"| {c['method']} | {c['frames']} | {c['learn_s']} | **{c['frames_per_s']}** | {c['updates']} | "
        f"{c['updates_per_s']} | {c['episodes']} |"
        for c in cases
    )
    atomic_write_text(
        out.with_suffix(".md"),
        f"# Online fine-tuning throughput (Sorting Canonical, from the cpu-preset BC checkpoint)\n\n"
        f"`{res['command']}`. {machine_line(res['machine'])}; commit `{res['machine']['git_commit']}`.\n\n"
        f"| method | env frames | learn s | env frames/s | updates | updates/s | episodes ended |\n"
        f"|---|---|---|---|---|---|---|\n{rows}\n\n"
        f"Collection runs in {cases[0]['workers']} worker processes (TorchRL MultiSyncCollector) while the main "
        f"process updates (UTD {cases[0]['utd']}, batch {cases[0]['batch_size']}); frames/s counts both.\n"
        + (f"\n{a.note}\n" if a.note else ""),
    )
    print(out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
