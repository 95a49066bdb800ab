"""ROI Align on batched boxes.

``impl="grid_sample"`` computes ``torchvision.ops.roi_align(aligned=True, sampling_ratio=1)`` with ONE
``F.grid_sample`` call: with one sample per bin, roi_align reads the bilinear value at the bin centre
``x1 * s - 0.5 + (j + 0.5) * bin_w``, clamps coordinates to ``[0, W - 1]`` and returns 0 for points
beyond ``[-1, W]``. ``grid_sample(align_corners=False, padding_mode="border")`` does the same interpolation
and clamping; the out-of-range zeros are reproduced with a multiplicative validity mask, so the two agree
for every box (to float rounding, about 1e-6), forward and backward. It is much faster than torchvision's CPU
kernel, whose backward is a scalar scatter loop.
``impl="torchvision"`` calls ``torchvision.ops.roi_align`` (the naive baseline).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.ops import roi_align as tv_roi_align

__all__ = ["RoIAlign", "roi_align_grid_sample"]


def roi_align_grid_sample(
    feat: torch.Tensor, boxes: torch.Tensor, output_size: int, spatial_scale: float
) -> torch.Tensor:
    """ROI Align of ``boxes`` (N, K, 4) XYXY (input pixels) on ``feat`` (N, C, h, w) -> (N, K, C, S, S)."""
    n, c, h, w = feat.shape
    k = boxes.shape[1]
    s = output_size
    boxes = boxes.to(feat.dtype) * spatial_scale - 0.5
    x1, y1, x2, y2 = boxes.unbind(-1)  # (N, K) each, in feature-pixel coordinates (centres at integers)
    steps = (torch.arange(s, device=feat.device, dtype=feat.dtype) + 0.5) / s  # (S,)
    xs = x1[..., None] + (x2 - x1)[..., None] * steps  # (N, K, S)
    ys = y1[..., None] + (y2 - y1)[..., None] * steps
    valid = ((xs >= -1.0) & (xs <= w)).unsqueeze(-2) & ((ys >= -1.0) & (ys <= h)).unsqueeze(-1)  # (N,K,S,S)
    gx = (2.0 * xs + 1.0) / w - 1.0  # pixel -> normalised, align_corners=False
    gy = (2.0 * ys + 1.0) / h - 1.0
    grid = torch.stack(
        [gx.unsqueeze(-2).expand(n, k, s, s), gy.unsqueeze(-1).expand(n, k, s, s)], dim=-1
    )  # (N, K, S_y, S_x, 2)
    out = F.grid_sample(
        feat, grid.reshape(n, k * s, s, 2), mode="bilinear", padding_mode="border", align_corners=False
    )  # (N, C, K * S, S)
    out = out.reshape(n, c, k, s, s).permute(0, 2, 1, 3, 4)
    return out * valid.unsqueeze(2).to(out.dtype)


class RoIAlign(nn.Module):
    """Batched ROI Align: ``feat`` (N, C, h, w), ``boxes`` (N, K, 4) XYXY pixels -> (N, K, C, S, S)."""

    def __init__(
        self,
        output_size: int = 6,
        spatial_scale: float = 1.0 / 8.0,
        impl: Literal["grid_sample", "torchvision"] = "grid_sample",
    ) -> None:
        super().__init__()
        if impl not in ("grid_sample", "torchvision"):
            raise ValueError(f"impl must be 'grid_sample' or 'torchvision', got {impl!r}")
        self.output_size = output_size
        self.spatial_scale = spatial_scale
        self.impl = impl

    def forward(self, feat: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        if boxes.ndim != 3 or boxes.shape[-1] != 4 or boxes.shape[0] != feat.shape[0]:
            raise ValueError(
                f"boxes must be (N, K, 4) with N = feat.shape[0] = {feat.shape[0]}, got {tuple(boxes.shape)}"
            )
        if self.impl == "grid_sample":
            return roi_align_grid_sample(feat, boxes, self.output_size, self.spatial_scale)
        n, k = boxes.shape[:2]
        out = tv_roi_align(
            feat,
            list(boxes.to(feat.dtype).unbind(0)),
            output_size=self.output_size,
            spatial_scale=self.spatial_scale,
            sampling_ratio=1,
            aligned=True,
        )
        return out.reshape(n, k, *out.shape[1:])
