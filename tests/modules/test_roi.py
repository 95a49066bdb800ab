from __future__ import annotations

import pytest
import torch
from torchvision.ops import roi_align

from viola_rl.modules import RoIAlign, roi_align_grid_sample


def _boxes(n: int, k: int, size: float, gen: torch.Generator) -> torch.Tensor:
    xy = torch.rand(n, k, 2, generator=gen) * (size + 12) - 6  # some boxes cross or leave the image
    wh = torch.rand(n, k, 2, generator=gen) * size / 2 + 0.3
    return torch.cat([xy, xy + wh], -1)


@pytest.mark.parametrize("scale,size", [(1 / 8, 16), (1 / 4, 12)])
def test_grid_sample_matches_torchvision_forward_and_grad(scale: float, size: int) -> None:
    gen = torch.Generator().manual_seed(0)
    feat = torch.randn(3, 5, size, size + 2, dtype=torch.float64, generator=gen, requires_grad=True)
    boxes = _boxes(3, 7, size / scale, gen).double()
    ours = roi_align_grid_sample(feat, boxes, 6, scale)
    ref = roi_align(feat, list(boxes.unbind(0)), 6, spatial_scale=scale, sampling_ratio=1, aligned=True)
    assert ours.shape == (3, 7, 5, 6, 6)
    torch.testing.assert_close(ours, ref.reshape(3, 7, 5, 6, 6), atol=1e-10, rtol=0)
    w = torch.randn(ours.shape, dtype=torch.float64, generator=gen)
    (g_ours,) = torch.autograd.grad((ours * w).sum(), feat)
    (g_ref,) = torch.autograd.grad((ref.reshape(ours.shape) * w).sum(), feat)
    torch.testing.assert_close(g_ours, g_ref, atol=1e-10, rtol=0)


def test_module_impls_agree_in_float32() -> None:
    gen = torch.Generator().manual_seed(1)
    feat = torch.randn(2, 8, 16, 16, generator=gen)
    boxes = _boxes(2, 4, 128, gen)
    a = RoIAlign(6, 1 / 8, impl="grid_sample")(feat, boxes)
    b = RoIAlign(6, 1 / 8, impl="torchvision")(feat, boxes)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="impl"):
        RoIAlign(impl="fast")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="boxes must be"):
        RoIAlign()(torch.zeros(2, 4, 8, 8), torch.zeros(3, 5, 4))
