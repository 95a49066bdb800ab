"""``viola-rl finetune``: online fine-tuning from the command line (every :class:`OnlineConfig` field is an
option, ``--method ibrl|awr|filtered_bc`` among them)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import types
import typing
from collections.abc import Sequence
from pathlib import Path

from viola_rl.agents.online import checkpoint
from viola_rl.agents.online.base import OnlineFinetuner
from viola_rl.agents.online.config import OnlineConfig
from viola_rl.args import COMMON, add_common, command_parser

__all__ = ["finetune_main"]

#: the help of each OnlineConfig field's option, in short (the field docs in config.py say more). A field
#: added to OnlineConfig without an entry here is refused when the parser is built.
FIELD_HELP = {
    "method": "ibrl: the critic picks between BC and RL proposals; awr: advantage-weighted BC of the GMM head "
    "with a state-value critic; filtered_bc: BC on demos + successful episodes",
    "variant": "task variant the online episodes are collected in",
    "horizon": "episode length in env steps while collecting (default: the task's evaluation horizon)",
    "num_workers": "collector processes (1: an in-process Collector; either way a resume continues the episodes "
    "in flight exactly, with as many workers); with --collector ray, Ray actors (the same checkpoint and resume)",
    "collector": "local: TorchRL's Collector / MultiSyncCollector here; ray: its RayCollector on a Ray cluster "
    '(pip install -e ".[distributed]"), weights synced each round',
    "ray_address": "with --collector ray: the cluster's address (default: a local cluster, or RAY_ADDRESS's)",
    "frames_per_batch": "env steps per collector batch, over all workers; updates run after each batch",
    "utd": "gradient updates per env step (IBRL pixel: 0.5)",
    "learning_starts": "env steps before the first update (the demos are in the buffer from the start)",
    "actor_pretrain_steps": "IBRL warm start: MSE steps fitting the RL actor to the demo actions before any env "
    "step (0: a fresh actor, IBRL as published)",
    "critic_pretrain_steps": "warm start: critic-only TD steps on demo batches (AWR: value-only steps); "
    "ignored by filtered BC",
    "actor_bc_alpha": "TD3+BC's regularised actor loss with this alpha (TD3+BC: 2.5; default: none, IBRL's "
    "actor loss -min Q)",
    "batch_size": "transitions per gradient step",
    "n_step": "steps of the n-step TD return",
    "gamma": "discount per env step",
    "tau": "Polyak rate of the target networks, in (0, 1]",
    "sigma": "std of the exploration noise on the RL proposal, and of the target/actor smoothing (action units)",
    "noise_clip": "clip of the target smoothing noise (action units)",
    "actor_dropout": "dropout probability in the RL actor",
    "lr": "Adam learning rate of the actor, the critics and (filtered BC, AWR, self-imitation) the BC head",
    "finetune_encoder": "also train the object-centric encoder (slow on CPU; not with awr)",
    "encoder_lr": "Adam learning rate of the encoder (with --finetune-encoder)",
    "bootstrap": "how acting and the TD target pick the action: ibrl (the critic's greedy choice between the BC "
    "and RL proposals), ibrl_soft (a softmax(soft_beta * Q) draw) or td3 (the RL actor alone)",
    "residual_scale": "in (0, 2]: the RL actor is a residual correction of the BC proposal of at most this much "
    "per action dimension (default: an action of its own, IBRL)",
    "steer_shift": "in (0, 3]: the RL actor steers the BC mixture, shifting each component's latent noise by at "
    "most this many of its standard deviations (default: none)",
    "steer_logit_shift": "with --steer-shift: the largest shift of each component's logit",
    "il_proposal": "IBRL's BC proposal: sample (a draw from the BC policy's GMM) or mode (its most probable "
    "component's mean)",
    "soft_beta": "inverse temperature of --bootstrap ibrl_soft",
    "il_samples": "BC proposals per state that the critic picks among (IBRL: 1)",
    "rl_proposal": "whether the RL actor proposes (--no-rl-proposal: the critic's best of --il-samples BC "
    "draws, EMaQ's operator)",
    "self_imitation": "IBRL: each update also takes filtered BC's step on the BC head",
    "awr_beta": "AWR: temperature of the weights exp(A / (awr_beta * std(A)))",
    "awr_max_weight": "AWR: clip of those weights",
    "awr_target": "AWR: the advantage's return: mc (the discounted return that followed the step) or td (the "
    "n-step TD target)",
    "cql_alpha": "weight of a conservative (CQL-style) critic term (0: IBRL as published)",
    "cql_actions": "uniform actions (and as many RL-actor actions) in the conservative term",
    "cql_calibrated": "with --cql-alpha: Cal-QL's bound, out-of-data values raised to the Monte-Carlo return",
    "cql_precision": "with --cql-alpha: fp32, or auto (bf16 autocast for the conservative term's out-of-data Q "
    "values where the hardware has bf16 kernels; the TD term and acting stay fp32)",
    "offline_fraction": "share of each batch drawn from the demonstrations, in (0, 1)",
    "online_capacity": "transitions the online replay buffer holds",
    "num_demos": "demonstrations loaded into the offline buffer (default: all)",
    "seed": "seed of fine-tuning: initialisation, exploration and the collection envs' scenes",
}
#: OnlineConfig fields with no option (the network widths are fixed by the checkpoint a run continues from)
NO_OPTION = ("hidden",)
#: fields whose option has the shared name of :data:`viola_rl.args.COMMON` (the field name stays an alias)
SHARED_NAMES = {"num_workers": "workers", "variant": "variant", "seed": "seed"}


def _add_config_options(p: argparse.ArgumentParser) -> None:
    """One option per OnlineConfig field, default None (= the config's own default, shown in the help)."""
    hints = typing.get_type_hints(OnlineConfig)
    for f in dataclasses.fields(OnlineConfig):
        if f.name in NO_OPTION:
            continue
        if f.name not in FIELD_HELP:
            raise TypeError(f"OnlineConfig.{f.name} has no help in viola_rl.agents.online.cli.FIELD_HELP")
        kind = hints[f.name]
        if typing.get_origin(kind) in (typing.Union, types.UnionType):  # X | None: an X
            kind = next(a for a in typing.get_args(kind) if a is not type(None))
        help_ = FIELD_HELP[f.name]
        help_ = help_ if "default" in help_ else f"{help_} (default: {f.default})"
        flag = f"--{f.name.replace('_', '-')}"
        shared = COMMON[SHARED_NAMES[f.name]][0] if f.name in SHARED_NAMES else ()
        flags = [*shared, *([flag] if flag not in shared else [])]
        kwargs: dict = dict(dest=f.name, default=None, help=help_)
        if typing.get_origin(kind) is typing.Literal:
            kwargs.update(choices=typing.get_args(kind))
        elif kind is bool:
            kwargs.update(action=argparse.BooleanOptionalAction)
        else:
            kwargs.update(type=kind, metavar=flags[0][2:].replace("-", "_").upper())
        if f.name == "variant":
            kwargs.update(choices=COMMON["variant"][1]["choices"])
        p.add_argument(*flags, **kwargs)


def _parser() -> argparse.ArgumentParser:
    p = command_parser(
        "viola-rl finetune",
        "Online fine-tuning of a BC policy (IBRL / AWR / filtered BC). The options after --checkpoint-every are "
        "the fields of OnlineConfig: those left out keep its defaults (when continuing a folder: the saved ones).",
    )
    p.add_argument(
        "model", metavar="MODEL",
        help="a VIOLA.save() file (model.pt) to start from, or an OnlineFinetuner.save() folder to continue",
    )  # fmt: skip
    add_common(
        p, "dataset", "task", "out",
        dataset={"help": "robomimic-layout HDF5 demos with obs/proposals for the offline buffer (needed with a "
                 "model file)"},
        task={"default": None, "help": "task to fine-tune on (default: the one the model records)"},
        out={"default": "runs/finetune", "help": "checkpoint folder (saved with the replay buffers)"},
    )  # fmt: skip
    p.add_argument("--frames", type=int, required=True, help="total env steps (counted over resumes)")
    p.add_argument("--checkpoint-every", type=int, default=5000, help="env steps between checkpoints")
    add_common(p, "device")
    _add_config_options(p)
    return p


def finetune_main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``viola-rl finetune MODEL --dataset demos.hdf5 --frames 20000 [--method filtered_bc]``."""
    from viola_rl.agents.imitation import ImitationAgent

    args = _parser().parse_args(argv)
    names = {f.name for f in dataclasses.fields(OnlineConfig)}
    overrides = {name: value for name, value in vars(args).items() if name in names and value is not None}
    src = Path(args.model)
    if src.is_file() and (Path(args.out) / "online.pt").is_file():  # the same command again: continue --out
        logging.getLogger(__name__).info("continuing the fine-tuning checkpointed in %s", args.out)
        src = Path(args.out)
    if src.is_dir():
        bc = ImitationAgent.load(src / "bc.pt", device=args.device) if args.device else None
        ft = OnlineFinetuner.load(src, bc_agent=bc, **overrides)
    elif not src.is_file():
        raise FileNotFoundError(f"no model file or fine-tuning folder at {src}")
    else:
        ft = OnlineFinetuner(
            ImitationAgent.load(src, device=args.device), args.task, dataset=args.dataset, **overrides
        )
    if src.is_dir() and ft.frames >= args.frames:
        checkpoint.finish_save(src)  # the last save may have been killed after its commit point
        logging.getLogger(__name__).info("%s already holds %d frames; nothing to do", src, ft.frames)
        return 0
    ft.learn(args.frames, checkpoint_dir=args.out, checkpoint_every=args.checkpoint_every)
    ft.save(args.out)
    logging.getLogger(__name__).info("saved %s after %d frames", args.out, ft.frames)
    return 0
