"""``viola-rl finetune``: online fine-tuning from the command line (every :class:`OnlineConfig` field is an
option, ``--method ibrl|awr|filtered_bc`` among them)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path

from viola_rl.agents.online.base import OnlineFinetuner
from viola_rl.agents.online.config import OnlineConfig

__all__ = ["finetune_main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="viola-rl finetune", description="Online fine-tuning (IBRL / AWR / filtered BC)"
    )
    p.add_argument("checkpoint", help="a VIOLA.save() file (bc.pt) or an OnlineFinetuner.save() directory")
    p.add_argument("--dataset", help="robomimic HDF5 demos (with obs/proposals) for the offline buffer")
    p.add_argument("--frames", type=int, required=True, help="total env steps (counted over resumes)")
    p.add_argument("--out", default="runs/finetune", help="checkpoint directory (saved with the buffers)")
    p.add_argument("--checkpoint-every", type=int, default=5000)
    for f in dataclasses.fields(OnlineConfig):
        if f.name not in ("hidden",):
            kind = (lambda v: v.lower() in ("1", "true", "yes")) if f.type in ("bool",) else None
            p.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind, default=None)
    return p


def finetune_main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``viola-rl finetune CHECKPOINT --dataset demos.hdf5 --frames 20000 [--method filtered_bc]``."""
    from viola_rl.agents.viola import VIOLA

    args = _parser().parse_args(argv)
    types = {f.name: f.type for f in dataclasses.fields(OnlineConfig)}
    overrides = {}
    for name, value in vars(args).items():
        if name in types and value is not None:
            t = types[name]
            overrides[name] = (
                int(value)
                if t in ("int", "int | None")
                else float(value)
                if t in ("float", "float | None")
                else value
            )
    src = Path(args.checkpoint)
    if src.is_dir():
        ft = OnlineFinetuner.load(src, **overrides)
    else:
        ft = OnlineFinetuner(VIOLA.load(src), dataset=args.dataset, **overrides)
    ft.learn(args.frames, checkpoint_dir=args.out, checkpoint_every=args.checkpoint_every)
    ft.save(args.out)
    logging.getLogger(__name__).info("saved %s after %d frames", args.out, ft.frames)
    return 0
