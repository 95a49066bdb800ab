"""The ``viola-rl`` command line.

Each subcommand is implemented by a ``main(argv)``-style function in the module that owns the feature; this file
only dispatches (lazily, so ``viola-rl --help`` does not import torch or MuJoCo).
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Sequence

from viola_rl.atomic import OutputError, OutputLockedError

# subcommand -> (module, function, one-line help, an example line for its --help). Two-word commands are
# written "group sub".
COMMANDS: dict[str, tuple[str, str, str, str]] = {
    "collect": (
        "viola_rl.data.collect",
        "main",
        "collect scripted-expert demonstrations into a robomimic HDF5",
        "viola-rl collect --task sorting --demos 50 --dataset data/sorting.hdf5 --image-size 64 --noise 0.05",
    ),
    "dataset info": (
        "viola_rl.data.validation",
        "info_main",
        "summarise and validate a robomimic HDF5 dataset",
        "viola-rl dataset info --dataset data/sorting.hdf5",
    ),
    "propose": (
        "viola_rl.proposals.dataset",
        "main",
        "add object proposals to every demo of a dataset",
        "viola-rl propose --dataset data/sorting.hdf5 --k 10",
    ),
    "rpn pretrain": (
        "viola_rl.proposals.pretrain",
        "main",
        "pretrain the class-agnostic RPN on random scenes",
        "viola-rl rpn pretrain --out runs/rpn",
    ),
    "rpn recall": (
        "viola_rl.proposals.recall",
        "main",
        "proposal recall at IoU 0.5 on fresh task scenes",
        "viola-rl rpn recall --tasks sorting --episodes 20",
    ),
    "initial-states": (
        "viola_envs.initial_states",
        "main",
        "generate or check the fixed evaluation scenes",
        "viola-rl initial-states verify",
    ),
    "scenes": (
        "viola_envs.contact_sheet",
        "main",
        "write a contact sheet PNG of every task and variant",
        "viola-rl scenes --out scenes.png",
    ),
    "train": (
        "viola_rl.commands.train",
        "main",
        "train a VIOLA (or baseline) policy by behavioural cloning",
        "viola-rl train --dataset data/sorting.hdf5 --preset cpu --policy viola --out runs/viola.pt",
    ),
    "eval": (
        "viola_rl.commands.eval",
        "main",
        "evaluate a policy on fixed initial states (parallel, resumable)",
        "viola-rl eval runs/viola.pt --variants canonical --split test --episodes 25",
    ),
    "eval-env": (
        "viola_rl.commands.eval_env",
        "main",
        "evaluate a policy in the robosuite env its dataset names (fixed seeds or the file's states)",
        "viola-rl eval-env runs/lift.pt --seeds 0-49 --workers 2",
    ),
    "collect-robosuite": (
        "viola_rl.data.episodes",
        "main",
        "scripted demos of robosuite's own envs (Lift, OSC_POSE) in robomimic's layout",
        "viola-rl collect-robosuite --env Lift --demos 50 --dataset data/lift.hdf5 --image-size 84",
    ),
    "teleop": (
        "viola_rl.commands.teleop",
        "main",
        "human teleoperation (keyboard or SpaceMouse) into a robomimic HDF5",
        "viola-rl teleop Lift data/lift.hdf5 --device keyboard --demos 5",
    ),
    "playback": (
        "viola_rl.commands.teleop",
        "playback_main",
        "render a demo of a robomimic HDF5 to MP4",
        "viola-rl playback --dataset data/lift.hdf5 --demo demo_0 --out demo_0.mp4",
    ),
    "open-loop": (
        "viola_rl.commands.open_loop",
        "main",
        "replay demos through a policy: per-dimension action error, gripper accuracy",
        "viola-rl open-loop runs/viola.pt --dataset data/sorting.hdf5",
    ),
    "tables": (
        "viola_rl.evaluation.tables",
        "tables_main",
        "collect results files into a Table-1 style Markdown table",
        "viola-rl tables runs/eval --md table.md --png table.png",
    ),
    "attention": (
        "viola_rl.commands.attention",
        "main",
        "draw the top-3 attended regions of a rollout",
        "viola-rl attention runs/viola.pt --episode 3 --out runs/attention",
    ),
    "pipeline": (
        "viola_rl.commands.pipeline",
        "main",
        "one task end to end: collect, propose, train VIOLA, evaluate (resumable; examples/bc_<task>.py)",
        "viola-rl pipeline --task kitchen --quick --workers 2",
    ),
    "finetune": (
        "viola_rl.agents.online",
        "finetune_main",
        "fine-tune a BC policy online (IBRL or filtered BC)",
        "viola-rl finetune runs/viola.pt --dataset data/sorting.hdf5 --method awr --frames 20000 --out runs/ft",
    ),
}


#: global options, accepted before or after the command
GLOBAL_FLAGS = {
    "--verbose": "show robosuite's import-time notices (VIOLA_RL_VERBOSE=1)",
    "--debug": "show the full traceback of an error instead of its one-line message",
}
#: errors a user can make at the command line (a wrong name, a missing or wrong file), and an output that cannot be
#: written (disk full, read-only, locked by another run): one line, no traceback
USER_ERRORS = (
    ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError, OutputError,
    OutputLockedError,
)  # fmt: skip


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: viola-rl [--version] [--verbose] [--debug] <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {c[2]}" for name, c in COMMANDS.items()]
    lines += ["", "options:", f"  {'--version':<{width}}  print the version and exit"]
    lines += [f"  {flag:<{width}}  {help_}" for flag, help_ in GLOBAL_FLAGS.items()]
    lines += ["", "Run `viola-rl <command> --help` for the options of one command."]
    return "\n".join(lines)


def _resolve(argv: Sequence[str]) -> tuple[str, list[str]] | None:
    if len(argv) >= 2 and f"{argv[0]} {argv[1]}" in COMMANDS:
        return f"{argv[0]} {argv[1]}", list(argv[2:])
    if argv and argv[0] in COMMANDS:
        return argv[0], list(argv[1:])
    return None


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("viola_rl")
    except PackageNotFoundError:  # run from a source tree that is not installed
        from viola_rl import __version__

        return __version__


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    flags = {flag for flag in GLOBAL_FLAGS if flag in argv}
    argv = [a for a in argv if a not in GLOBAL_FLAGS]
    if "--verbose" in flags:
        os.environ["VIOLA_RL_VERBOSE"] = "1"  # read when viola_envs is imported, here and in workers
    if argv[:1] == ["--version"]:
        print(f"viola-rl {_version()}")
        return 0
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    resolved = _resolve(argv)
    if resolved is None:
        groups = sorted({name.split()[0] for name in COMMANDS})
        print(
            f"viola-rl: unknown command {' '.join(argv[:2])!r}; valid commands: {', '.join(groups)}\n",
            file=sys.stderr,
        )
        print(_usage(), file=sys.stderr)
        return 2
    name, rest = resolved
    module_name, func_name, _, example = COMMANDS[name]
    func = getattr(importlib.import_module(module_name), func_name)
    asks_help = any(a in ("-h", "--help") for a in rest)
    try:
        result = func(rest)
    except SystemExit as e:  # argparse: --help (0) or a usage error (2, already printed)
        if asks_help and not e.code:
            print(f"\nexample:\n  {example}")
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except KeyboardInterrupt:
        print(f"viola-rl {name}: interrupted", file=sys.stderr)
        return 130
    except USER_ERRORS as e:
        if "--debug" in flags:
            raise
        message = " ".join(str(e).split()) or type(e).__name__
        print(f"viola-rl {name}: error: {message} (--debug shows the traceback)", file=sys.stderr)
        return 1
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
