"""``viola-rl open-loop``: replay demonstrations through a saved policy and compare its actions with theirs."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from viola_rl.agents.imitation import ImitationAgent
from viola_rl.args import add_common, command_parser
from viola_rl.evaluation import open_loop
from viola_rl.evaluation.open_loop import open_loop_errors

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    p = command_parser("viola-rl open-loop", open_loop.__doc__.splitlines()[0])
    p.add_argument(
        "model",
        metavar="MODEL",
        help="model file written by viola-rl train or an agent's save() (VIOLA, VIOLAPatch, BC, BCRNN)",
    )
    add_common(
        p, "dataset", "threads",
        dataset={"required": True, "help": "robomimic-layout HDF5 file of demonstrations with obs/proposals"},
    )  # fmt: skip
    p.add_argument(
        "--split", default="valid", help="mask name of the demos to replay (train, valid) or 'all'"
    )
    p.add_argument("--demos", type=int, default=None, help="replay only the first N demos of the split")
    p.add_argument("--sampled", action="store_true", help="sample actions instead of the most probable mode")
    p.add_argument("--json", default=None, help="also write the result to this JSON file")
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    agent = ImitationAgent.load(a.model)
    res = open_loop_errors(agent, a.dataset, split=None if a.split == "all" else a.split,
                           max_demos=a.demos, deterministic=not a.sampled)  # fmt: skip
    for d in res["demos"]:
        mse = " ".join(f"{v:.3f}" for v in d["mse_per_dim"])
        print(
            f"{d['demo']:>10}  steps {d['steps']:4d}  mse/dim {mse}  gripper sign {d['gripper_sign_accuracy']:.3f}"
        )
    mse = " ".join(f"{v:.3f}" for v in res["mse_per_dim"])
    print(f"{'all':>10}  steps {res['steps']:4d}  mse/dim {mse}  gripper sign {res['gripper_sign_accuracy']:.3f}"
          f"  (finger-opening rule: {res['finger_rule_accuracy']:.3f})")  # fmt: skip
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    return 0
