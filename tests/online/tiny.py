"""The tiny BC agent and online settings the online tests share (seconds per test on CPU, no GPU)."""

from __future__ import annotations

import torch
from torch import nn

from viola_rl.agents.imitation import ImitationAgent

TINY = dict(policy="patch", image_size=32, history=3, embed_dim=16, num_layers=1, num_heads=2, head_dim=8,
            ff_dim=32, mlp_dims=(32,), patch_grid=2)  # fmt: skip
ONLINE = dict(num_workers=1, frames_per_batch=8, batch_size=16, hidden=(32, 32), horizon=10, utd=0.5)


def tiny_bc() -> ImitationAgent:
    """A fresh untrained Patch agent at 32 px (seeded, so two calls give the same weights)."""
    torch.manual_seed(0)
    return ImitationAgent("sorting", None, preset="quick", logger=None, **TINY)


def tiny_viola_bc(k: int = 4) -> ImitationAgent:
    """A fresh untrained VIOLA (region tokens, reads ``proposals``) agent at 32 px, proposing with an untrained
    tiny sim RPN (its own proposal module: what the collector envs propose with)."""
    from viola_rl.proposals.base import ProposalModule
    from viola_rl.proposals.rpn import SimRPN

    torch.manual_seed(0)
    cfg = {**TINY, "policy": "viola", "num_proposals": k}
    cfg.pop("patch_grid")
    rpn = ProposalModule(SimRPN(width=8, channels=16).configure(k=k))
    return ImitationAgent("sorting", None, preset="quick", logger=None, proposal_module=rpn, **cfg)


class BowlCritic(nn.Module):
    """A critic head with a known peak: Q(s, a) = 5 - |a - center|^2, so the proposal nearest ``center`` wins."""

    def __init__(self, center: torch.Tensor) -> None:
        super().__init__()
        self.center = nn.Parameter(center.clone())

    def forward(self, embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return 5.0 - ((action - self.center) ** 2).sum(-1, keepdim=True)
