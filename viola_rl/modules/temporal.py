"""Temporal positional code: sinusoidal over the index in the window, base 10, times a learnable scalar."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["TemporalCode", "sinusoidal_code"]


def sinusoidal_code(positions: torch.Tensor, dim: int, base: float = 10.0) -> torch.Tensor:
    """(...,) positions -> (..., dim): ``[sin(p * f_i), cos(p * f_i)]`` with ``f_i = base^(-2i/dim)``."""
    if dim % 2 != 0:
        raise ValueError(f"the temporal code needs an even dimension, got {dim}")
    i = torch.arange(dim // 2, device=positions.device, dtype=torch.float32)
    freqs = base ** (-2.0 * i / dim)
    angles = positions.float()[..., None] * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class TemporalCode(nn.Module):
    """Adds ``scale * code(t)`` to every token of step ``t`` (t = index in the window, 0 = oldest).

    Input/output (B, T, N, D). ``scale`` is a learnable scalar initialised to 1.
    """

    def __init__(self, dim: int, base: float = 10.0) -> None:
        super().__init__()
        self.dim = dim
        self.base = base
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        t = tokens.shape[1]
        code = sinusoidal_code(torch.arange(t, device=tokens.device), self.dim, self.base)
        return tokens + (self.scale * code).to(tokens.dtype)[None, :, None, :]
