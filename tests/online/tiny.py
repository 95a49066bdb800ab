"""The tiny BC agent and online settings the online tests share (seconds per test on CPU, no GPU)."""

from __future__ import annotations

import torch

from viola_rl.agents.viola import VIOLA

TINY = dict(policy="patch", image_size=32, history=3, embed_dim=16, num_layers=1, num_heads=2, head_dim=8,
            ff_dim=32, mlp_dims=(32,), patch_grid=2)  # fmt: skip
ONLINE = dict(num_workers=1, frames_per_batch=8, batch_size=16, hidden=(32, 32), horizon=10, utd=0.5)


def tiny_bc() -> VIOLA:
    """A fresh untrained Patch agent at 32 px (seeded, so two calls give the same weights)."""
    torch.manual_seed(0)
    return VIOLA("sorting", None, preset="quick", logger=None, **TINY)
