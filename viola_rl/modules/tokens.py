"""Per-step tokens of VIOLA: region tokens, global context, eye-in-hand and proprio tokens."""

from __future__ import annotations

import torch
from torch import nn

from viola_rl.modules.roi import RoIAlign
from viola_rl.modules.trunks import SpatialSoftmax

__all__ = ["BoxPositionCode", "RegionTokens", "KeypointToken", "box_position_code"]


def box_position_code(boxes: torch.Tensor, image_size: int, dim: int) -> torch.Tensor:
    """Sinusoidal code of XYXY pixel boxes (..., 4) -> (..., dim).

    Boxes are normalised by the image size; each of the 4 coordinates gets ``dim / 8`` frequencies
    ``10^(-k / (dim / 2))`` for ``k = 0, 4, 8, ...`` (for dim 64: 8 frequencies 10^(-k/32), k = 0..28), sin and
    cos, so ``4 * 2 * dim / 8 = dim`` numbers laid out per coordinate as ``[sin..., cos...]``.
    """
    if dim % 8 != 0:
        raise ValueError(f"the box position code needs a dimension divisible by 8, got {dim}")
    n_freq = dim // 8
    k = torch.arange(0, 4 * n_freq, 4, device=boxes.device, dtype=torch.float32)
    freqs = 10.0 ** (-k / (dim / 2))
    angles = (boxes.float() / image_size)[..., None] * freqs  # (..., 4, n_freq)
    code = torch.cat([angles.sin(), angles.cos()], dim=-1)  # (..., 4, 2 * n_freq)
    return code.flatten(-2)


class BoxPositionCode(nn.Module):
    """``scale * box_position_code(boxes)`` with a learnable scalar ``scale`` (init 1)."""

    def __init__(self, image_size: int, dim: int) -> None:
        super().__init__()
        self.image_size = image_size
        self.dim = dim
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, boxes: torch.Tensor) -> torch.Tensor:
        return self.scale * box_position_code(boxes, self.image_size, self.dim)


class RegionTokens(nn.Module):
    """ROI Align (S x S) on the workspace map -> flatten -> Linear(C * S * S, D), plus the box position code.

    ``feat`` (N, C, h, w), ``boxes`` (N, K, 4) XYXY pixels -> (N, K, D). ``visual`` / ``position`` switch the
    two parts off for the ablations (at least one must stay on). In training mode, ``box_noise`` pixels of
    uniform noise are added to the boxes (both parts see the same noisy boxes).
    """

    def __init__(
        self,
        in_channels: int,
        dim: int,
        image_size: int,
        *,
        roi_size: int = 6,
        box_noise: float = 1.0,
        visual: bool = True,
        position: bool = True,
        roi_impl: str = "grid_sample",
        feat_stride: int = 8,
    ) -> None:
        super().__init__()
        if not (visual or position):
            raise ValueError("RegionTokens needs visual=True or position=True (or drop the region tokens)")
        self.visual, self.position, self.box_noise = visual, position, box_noise
        self.dim = dim
        if visual:
            self.roi = RoIAlign(roi_size, 1.0 / feat_stride, impl=roi_impl)  # type: ignore[arg-type]
            self.proj = nn.Linear(in_channels * roi_size * roi_size, dim)
        if position:
            self.pos = BoxPositionCode(image_size, dim)

    def forward(self, feat: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        boxes = boxes.float()
        if self.training and self.box_noise > 0:
            boxes = boxes + (torch.rand_like(boxes) * 2.0 - 1.0) * self.box_noise
        n, k = boxes.shape[:2]
        out = torch.zeros(n, k, self.dim, device=boxes.device, dtype=torch.float32)
        if self.visual:
            rois = self.roi(feat.float(), boxes)  # (N, K, C, S, S) float32
            out = out + self.proj(rois.flatten(2))
        if self.position:
            out = out + self.pos(boxes)
        return out


class KeypointToken(nn.Module):
    """Spatial softmax (``num_kp`` keypoints) on a feature map -> Linear(2 * num_kp, D): (N, C, h, w) -> (N, D)."""

    def __init__(self, in_channels: int, num_kp: int, dim: int) -> None:
        super().__init__()
        self.keypoints = SpatialSoftmax(in_channels, num_kp)
        self.proj = nn.Linear(2 * num_kp, dim)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.proj(self.keypoints(feat))
