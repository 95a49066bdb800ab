"""VIOLA's temporal transformer: pre-LN blocks, bias-free q/k/v, block-causal attention over time steps."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["TemporalTransformer", "block_causal_mask", "DropPath"]


def block_causal_mask(
    num_steps: int,
    tokens_per_step: int,
    step_mask: torch.Tensor | None = None,
    *,
    causal: bool = True,
    device: torch.device | None = None,
) -> torch.Tensor:
    """Boolean attention mask (True = may attend) over ``num_steps * tokens_per_step`` tokens.

    Every token of step t sees all tokens of steps <= t (``causal=True``) or only of step t (``causal=False``,
    the "current step only" ablation). With ``step_mask`` (B, T) bool (False = padding), no token attends to a
    padded step's tokens except the padded step itself (so padded rows are never empty and stay finite, and
    real steps never read padding). Returns (L, L) without ``step_mask``, else (B, 1, L, L).
    """
    steps = torch.arange(num_steps, device=device).repeat_interleave(tokens_per_step)
    allowed = steps[:, None] >= steps[None, :] if causal else steps[:, None] == steps[None, :]
    if step_mask is None:
        return allowed
    key_ok = step_mask.to(torch.bool).repeat_interleave(tokens_per_step, dim=1)  # (B, L)
    same = steps[:, None] == steps[None, :]
    return (allowed & (key_ok[:, None, :] | same)).unsqueeze(1)


class DropPath(nn.Module):
    """Stochastic depth: drops the whole residual branch per sample with probability ``p`` in training."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        shape = (x.shape[0],) + (1,) * (x.ndim - 1)
        return x * x.new_empty(shape).bernoulli_(keep) / keep


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, head_dim: int, ff_dim: int, dropout: float, drop_path: float):
        super().__init__()
        self.heads, self.head_dim, self.dropout = heads, head_dim, dropout
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * heads * head_dim, bias=False)
        self.out = nn.Linear(heads * head_dim, dim)
        self.drop1 = nn.Dropout(dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(
            nn.Linear(dim, ff_dim),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(ff_dim, dim),
            nn.Dropout(dropout),
        )
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(b, n, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        p = self.dropout if self.training else 0.0
        attn = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        x = x + self.drop1(self.out(attn.transpose(1, 2).reshape(b, n, -1)))
        return x + self.drop_path(self.ff(self.norm2(x)))


class TemporalTransformer(nn.Module):
    """Stack of pre-LN blocks over (B, T, N, D) tokens with a block-causal mask; no final norm.

    ``forward(tokens, step_mask=None)`` -> (B, T, N, D). Always runs in float32 (autocast disabled).
    """

    def __init__(
        self,
        dim: int = 64,
        num_layers: int = 4,
        heads: int = 6,
        head_dim: int = 64,
        ff_dim: int = 256,
        dropout: float = 0.1,
        drop_path: float = 0.1,
        causal: bool = True,
    ) -> None:
        super().__init__()
        self.causal = causal
        self.blocks = nn.ModuleList(
            [_Block(dim, heads, head_dim, ff_dim, dropout, drop_path) for _ in range(num_layers)]
        )

    def forward(self, tokens: torch.Tensor, step_mask: torch.Tensor | None = None) -> torch.Tensor:
        b, t, n, d = tokens.shape
        mask = block_causal_mask(t, n, step_mask, causal=self.causal, device=tokens.device)
        with torch.autocast(device_type=tokens.device.type, enabled=False):
            x = tokens.float().reshape(b, t * n, d)
            for block in self.blocks:
                x = block(x, mask)
        return x.reshape(b, t, n, d)
