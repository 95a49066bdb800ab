"""``viola-rl train``: behavioural cloning of a VIOLA (or baseline) policy on a robomimic HDF5 dataset.

``torchrun --nproc_per_node N -m viola_rl train ...`` trains with N data-parallel processes
(:mod:`viola_rl.distributed`): the preset's batch is the global batch, rank 0 writes the run folder.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from viola_rl.args import add_common, command_parser

__all__ = ["main"]


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _train_parser() -> argparse.ArgumentParser:
    p = command_parser(
        "viola-rl train",
        "Train a VIOLA (or baseline) policy by behavioural cloning. Under torchrun (torchrun "
        "--nproc_per_node N -m viola_rl train ...) N processes share the preset's batch (gloo on the CPU, "
        "NCCL with --device cuda); rank 0 writes checkpoints, logs and the model.",
    )
    add_common(
        p, "dataset", "task", "preset",
        dataset={"required": True, "help": "robomimic-layout HDF5 file of demonstrations with obs/proposals"},
        task={"default": None, "help": "task name (default: the one the dataset's env_args record)"},
        preset={"help": "training preset: paper (the paper's settings), cpu (a 2-core budget) or quick (smoke)"},
    )  # fmt: skip
    p.add_argument("--policy", default=None, choices=["viola", "bc", "bc_rnn", "patch"],
                   help="policy architecture (default: the preset's, viola)")  # fmt: skip
    p.add_argument("--total-steps", type=int, default=None, help="gradient steps (default: the preset's)")
    p.add_argument("--epochs", type=float, default=None,
                   help="passes over the training windows, instead of --total-steps")  # fmt: skip
    add_common(
        p, "device", "threads",
        threads={"default": None,
                 "help": "torch threads of this process (default: torch's, OMP_NUM_THREADS or the cores); 1 "
                         "beside other jobs (docs/scaling.md)"},
    )  # fmt: skip
    p.add_argument("--logger", default="csv", choices=["csv", "tensorboard", "wandb", "none"],
                   help="where training metrics are logged (under --log-dir)")  # fmt: skip
    p.add_argument("--log-dir", default="runs", help="folder of the run folders")
    p.add_argument("--exp-name", default=None, help="run folder name (reuse it with --resume)")
    p.add_argument(
        "--resume", action="store_true", help="continue from <log-dir>/<exp-name>/checkpoints/last.pt"
    )
    add_common(p, "out", out={"help": "where to save the model (default: <log-dir>/<exp-name>/model.pt)"})
    p.add_argument(
        "--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE",
        help="any hyperparameter, JSON values (repeatable: --set lr=3e-4 --set snapshot_every=1000)",
    )  # fmt: skip
    add_common(
        p, "seed",
        seed={"default": None,
              "help": "training seed: initialisation, data order and augmentation (default: the preset's, 7)"},
    )  # fmt: skip
    p.add_argument("--lr", type=float, default=None, help="learning rate (default: the preset's)")
    p.add_argument("--k", type=int, default=None, help="proposals per frame K (default: the preset's)")
    from viola_rl.data.describe import add_obs_key_flags

    add_obs_key_flags(p)
    add_common(p, "progress")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``viola-rl train``: train on a dataset, save the model, print where it went."""
    args = _train_parser().parse_args(argv)
    if not Path(
        args.dataset
    ).is_file():  # refused before torch builds anything (one line at the command line)
        raise FileNotFoundError(f"dataset not found: {args.dataset}")
    # torch and the model stack: only once the arguments are good
    from viola_rl.agents.imitation import ImitationAgent
    from viola_rl.distributed import env_context

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    hp: dict[str, Any] = {}
    for item in args.set:
        if "=" not in item:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        hp[key] = _parse_value(value)
    if args.policy:
        hp["policy"] = args.policy
    if args.seed is not None:
        hp["seed"] = args.seed
    if args.lr is not None:
        hp["lr"] = args.lr
    if args.device:
        hp["device"] = args.device
    if args.k is not None:
        hp["num_proposals"] = args.k
    from viola_rl.data.describe import obs_keys_from_args

    hp["obs_keys"] = obs_keys_from_args(args, args.dataset)
    logger = None if args.logger == "none" else args.logger
    ctx = env_context()
    model = ImitationAgent(
        args.task,
        args.dataset,
        args.preset,
        logger=logger,
        log_dir=args.log_dir,
        exp_name=args.exp_name,
        **hp,
    )
    if ctx is not None and args.exp_name is None:  # one run folder for the job: rank 0's default name
        model.exp_name = _shared_name(model.exp_name, model.device)
    steps_run: list[int] = []
    try:
        model.learn(
            args.total_steps, args.epochs, progress_bar=not args.no_progress, resume=args.resume,
            callback=lambda trainer, metrics: steps_run.append(trainer.step),
        )  # fmt: skip
        out = Path(args.out) if args.out else model.log_dir / model.exp_name / "model.pt"
        if args.resume and not steps_run and out.is_file():  # the run had finished: this is its model file
            print(f"{out} is up to date: the run had finished (step {model.trainer.step}); nothing written")
            return 0
        if ctx is None or ctx.is_main:
            model.save(out)
            print(
                f"saved {out} (best selection loss {model.trainer.best_loss:.4f} at step "
                f"{model.trainer.best_step})"
            )
    finally:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()
    return 0


def _shared_name(name: str, device: Any) -> str:
    """Rank 0's ``name``, given to every rank (a default run name holds each process's start time)."""
    import torch.distributed as dist

    from viola_rl.distributed import init_process_group

    init_process_group(device)
    names = [name]
    dist.broadcast_object_list(names, src=0)
    return names[0]
