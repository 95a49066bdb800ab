"""VIOLA on Kitchen, end to end: demos -> proposals -> behavioural cloning -> evaluation on fixed scenes.

    python examples/bc_kitchen.py            # the cpu preset; evaluation at the task's horizon
    python examples/bc_kitchen.py --quick    # the whole pipeline in a few minutes (success rate meaningless)
    python examples/bc_kitchen.py --help

Everything goes to ``--out`` (default ``outputs/bc_kitchen``); re-running reuses what exists (demos, proposals,
the trained model and the evaluation) and redoes only what is missing. Outputs: ``results.json``,
``learning_curve.png`` (with the ``plots`` extra, matplotlib), ``rollout.mp4``, ``model.pt``, training logs
in ``runs/``. The stages are :mod:`viola_rl.commands.pipeline` (``viola-rl pipeline --task kitchen``).
"""

from __future__ import annotations

import sys

from viola_rl.commands.pipeline import parse_args, run


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(argv, task="kitchen", example="python examples/bc_kitchen.py --quick"))


if __name__ == "__main__":
    sys.exit(main())
