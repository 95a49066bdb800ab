"""Tiny agents and a tiny synthetic dataset shared by the evaluation tests."""

from __future__ import annotations

from pathlib import Path

import torch

from viola_rl.agents.imitation import ImitationAgent
from viola_rl.data.synthetic import write_synthetic
from viola_rl.proposals.base import ProposalModule
from viola_rl.proposals.rpn import SimRPN

SIZE, K, T = 32, 4, 3


def make_dataset(path: Path) -> Path:
    return write_synthetic(path, [8, 9], image_size=SIZE, num_proposals=K, action_dim=4, seed=0)


def make_agent(dataset: Path | None, tmp: Path, policy: str = "viola", **kw) -> ImitationAgent:
    """A quick-preset agent on the sorting task (untrained unless ``learn`` is called); proposals from an
    untrained sim RPN (same cost and interface as the shipped one)."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    agent = ImitationAgent(
        "sorting", dataset, "quick", policy=policy, log_dir=tmp, exp_name=f"run_{policy}", logger=None,
        history=T, total_steps=2, **kw,
    )  # fmt: skip
    agent.proposal_module = ProposalModule(SimRPN(width=8, channels=16).configure(k=K))
    return agent
