"""Convolutional trunks and spatial-softmax keypoints.

The ResNet-18 is torchvision's layout built from scratch (``weights=None``); VIOLA keeps ``conv1 ... layer2``
(stride 8, 128 channels) and robomimic's ResNet18Conv keeps everything up to ``layer4`` (stride 32, 512 channels).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models import resnet18

__all__ = ["ResNet18Trunk", "SpatialSoftmax"]


class ResNet18Trunk(nn.Module):
    """ResNet-18 (random init) cut after ``layer2`` (default) or ``layer4``.

    Input (N, 3, H, W) float in [0, 1]; output (N, 128, H/8, W/8) for ``depth="layer2"`` or
    (N, 512, H/32, W/32) for ``depth="layer4"``.
    """

    def __init__(self, depth: str = "layer2") -> None:
        super().__init__()
        keep = {"layer2": 6, "layer4": 8}
        if depth not in keep:
            raise ValueError(f"depth must be one of {sorted(keep)}, got {depth!r}")
        net = resnet18(weights=None)
        self.body = nn.Sequential(*list(net.children())[: keep[depth]])
        self.out_channels = 128 if depth == "layer2" else 512
        self.stride = 8 if depth == "layer2" else 32

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class SpatialSoftmax(nn.Module):
    """1x1 conv to ``num_kp`` maps, softmax over space, expected (x, y) in [-1, 1].

    Input (N, C, h, w); output (N, 2 * num_kp) laid out as ``[x_0, y_0, x_1, y_1, ...]`` (robomimic's
    convention; temperature 1, not learnable). Runs in float32 whatever the input dtype.
    """

    def __init__(self, in_channels: int, num_kp: int, temperature: float = 1.0) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, num_kp, kernel_size=1)
        self.num_kp = num_kp
        self.temperature = temperature

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        feat = feat.float()
        maps = self.conv(feat)
        n, k, h, w = maps.shape
        attn = F.softmax(maps.reshape(n, k, h * w) / self.temperature, dim=-1)
        ys = torch.linspace(-1.0, 1.0, h, device=feat.device, dtype=attn.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=feat.device, dtype=attn.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        ex = (attn * grid_x.reshape(1, 1, -1)).sum(-1)
        ey = (attn * grid_y.reshape(1, 1, -1)).sum(-1)
        return torch.stack([ex, ey], dim=-1).reshape(n, 2 * k)
