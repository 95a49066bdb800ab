"""The ``viola-rl`` command line.

Each subcommand is implemented by a ``main(argv)``-style function in the module that owns the feature; this file
only dispatches (lazily, so ``viola-rl --help`` does not import torch or MuJoCo).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

# subcommand -> (module, function, one-line help). Two-word commands are written "group sub".
COMMANDS: dict[str, tuple[str, str, str]] = {
    "collect": (
        "viola_rl.data.collect",
        "main",
        "collect scripted-expert demonstrations into a robomimic HDF5",
    ),
    "dataset info": ("viola_rl.data.hdf5", "info_main", "summarise and validate a robomimic HDF5 dataset"),
    "propose": ("viola_rl.proposals.dataset", "main", "add object proposals to every demo of a dataset"),
    "rpn pretrain": (
        "viola_rl.proposals.pretrain",
        "main",
        "pretrain the class-agnostic RPN on random scenes",
    ),
    "rpn recall": ("viola_rl.proposals.recall", "main", "proposal recall at IoU 0.5 on fresh task scenes"),
    "initial-states": ("viola_envs.initial_states", "main", "generate or check the fixed evaluation scenes"),
    "scenes": ("viola_envs.contact_sheet", "main", "write a contact sheet PNG of every task and variant"),
    "train": (
        "viola_rl.commands.train",
        "main",
        "train a VIOLA (or baseline) policy by behavioural cloning",
    ),
    "eval": (
        "viola_rl.commands.eval",
        "main",
        "evaluate a policy on fixed initial states (parallel, resumable)",
    ),
    "open-loop": (
        "viola_rl.commands.open_loop",
        "main",
        "replay demos through a policy: per-dimension action error, gripper accuracy",
    ),
    "tables": (
        "viola_rl.evaluation.tables",
        "tables_main",
        "collect results files into a Table-1 style Markdown table",
    ),
    "attention": (
        "viola_rl.commands.attention",
        "main",
        "draw the top-3 attended regions of a rollout",
    ),
    "finetune": (
        "viola_rl.agents.online",
        "finetune_main",
        "fine-tune a BC policy online (IBRL or filtered BC)",
    ),
}


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: viola-rl <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, _, help_) in COMMANDS.items()]
    lines += ["", "Run `viola-rl <command> --help` for the options of one command."]
    return "\n".join(lines)


def _resolve(argv: Sequence[str]) -> tuple[str, list[str]] | None:
    if len(argv) >= 2 and f"{argv[0]} {argv[1]}" in COMMANDS:
        return f"{argv[0]} {argv[1]}", list(argv[2:])
    if argv and argv[0] in COMMANDS:
        return argv[0], list(argv[1:])
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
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
    module_name, func_name, _ = COMMANDS[name]
    func = getattr(importlib.import_module(module_name), func_name)
    result = func(rest)
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
