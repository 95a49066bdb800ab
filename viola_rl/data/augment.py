"""Data augmentation for (B, T) training batches (TensorDicts) and per-demonstration colour jitter.

Every module takes a TensorDict of shape ``(B, T)`` (images CHW uint8 under ``agentview_image`` /
``robot0_eye_in_hand_image``, boxes under ``proposals``) and returns it with the augmented entries
replaced, on the batch's device. Random draws are per sub-trajectory (index ``b``) so that a window is
augmented consistently across time, except :class:`RandomErasing`, which is per image as in VIOLA.
Modules do nothing in ``eval()`` mode.

torchvision's transforms draw one set of parameters per call (or loop over samples); these modules
draw per-row parameters in one vectorised call instead, which is why they are written here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from viola_rl.keys import IMAGE_KEYS

__all__ = [
    "IMAGE_KEYS",
    "BoxNoise",
    "ColorJitter",
    "RandomErasing",
    "RandomShift",
    "color_jitter",
    "make_augmentation",
    "sample_jitter_params",
]


# --------------------------------------------------------------------------- colour jitter (functional)
def _gray(x: torch.Tensor) -> torch.Tensor:
    r, g, b = x.unbind(-3)
    return (0.299 * r + 0.587 * g + 0.114 * b).unsqueeze(-3)


def _rgb_to_hsv(x: torch.Tensor) -> torch.Tensor:
    r, g, b = x.unbind(-3)
    maxc, _ = x.max(-3)
    minc, _ = x.min(-3)
    delta = maxc - minc
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    s = torch.where(
        maxc > 0, delta / torch.where(maxc > 0, maxc, torch.ones_like(maxc)), torch.zeros_like(maxc)
    )
    h = torch.where(
        maxc == r, ((g - b) / safe) % 6, torch.where(maxc == g, (b - r) / safe + 2, (r - g) / safe + 4)
    )
    h = torch.where(delta > 0, h / 6.0, torch.zeros_like(h)) % 1.0
    return torch.stack((h, s, maxc), -3)


def _hsv_to_rgb(x: torch.Tensor) -> torch.Tensor:
    h, s, v = x.unbind(-3)
    out = []
    for n in (5.0, 3.0, 1.0):
        k = (n + h * 6.0) % 6.0
        out.append(v - v * s * torch.clamp(torch.minimum(k, 4.0 - k), 0.0, 1.0))
    return torch.stack(out, -3)


def sample_jitter_params(
    n: int,
    *,
    brightness: float = 0.3,
    contrast: float = 0.3,
    saturation: float = 0.3,
    hue: float = 0.05,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Draw ``n`` jitter parameter rows ``(brightness, contrast, saturation, hue)`` as torchvision does.

    Factors are uniform in ``[1 - x, 1 + x]`` (hue: uniform in ``[-hue, hue]``). Returns ``(n, 4)`` float32.
    """
    u = torch.rand(n, 4, generator=generator, device=device) * 2.0 - 1.0
    scale = torch.tensor([brightness, contrast, saturation, hue], device=device)
    params = u * scale
    params[:, :3] += 1.0
    return params


def color_jitter(
    images: torch.Tensor, params: torch.Tensor, order: Sequence[int] = (0, 1, 2, 3)
) -> torch.Tensor:
    """Apply brightness, contrast, saturation and hue jitter to CHW images.

    Args:
        images: ``(..., 3, H, W)`` uint8 (0-255) or float (0-1) images.
        params: ``(..., 4)`` rows from :func:`sample_jitter_params` whose leading dims broadcast against
            the images' leading dims (e.g. ``(B, 1, 4)`` for ``(B, T, 3, H, W)`` images: one draw per row,
            shared over time).
        order: the order in which the four adjustments are applied (torchvision draws a permutation).

    Returns:
        Images of the input dtype.
    """
    if images.shape[-3] != 3:
        raise ValueError(f"color_jitter expects (..., 3, H, W) RGB images, got shape {tuple(images.shape)}")
    is_uint8 = images.dtype == torch.uint8
    x = images.float() / 255.0 if is_uint8 else images
    p = params.to(x.device, torch.float32)[..., None, None, None, :]  # (..., 1, 1, 1, 4)
    for op in order:
        f = p[..., op]
        if op == 0:
            x = (x * f).clamp(0.0, 1.0)
        elif op == 1:
            mean = _gray(x).mean(dim=(-3, -2, -1), keepdim=True)
            x = (f * x + (1.0 - f) * mean).clamp(0.0, 1.0)
        elif op == 2:
            x = (f * x + (1.0 - f) * _gray(x)).clamp(0.0, 1.0)
        elif op == 3:
            hsv = _rgb_to_hsv(x)
            h = (hsv[..., 0:1, :, :] + f) % 1.0
            x = _hsv_to_rgb(torch.cat((h, hsv[..., 1:, :, :]), -3)).clamp(0.0, 1.0)
        else:
            raise ValueError(f"jitter order entries must be 0..3, got {op}")
    if is_uint8:
        return (x * 255.0).round_().to(torch.uint8)
    return x


# --------------------------------------------------------------------------- modules
def _present(td: TensorDictBase, keys: Sequence[str]) -> list[str]:
    return [k for k in keys if k in td.keys()]


def _check_bt(td: TensorDictBase, name: str) -> tuple[int, int]:
    if td.batch_dims != 2:
        raise ValueError(f"{name} expects a (B, T) TensorDict, got batch_size {tuple(td.batch_size)}")
    return td.batch_size[0], td.batch_size[1]


class ColorJitter(nn.Module):
    """Colour jitter with one draw per sub-trajectory, the same for every step and every camera."""

    def __init__(
        self,
        keys: Sequence[str] = IMAGE_KEYS,
        *,
        brightness: float = 0.3,
        contrast: float = 0.3,
        saturation: float = 0.3,
        hue: float = 0.05,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.keys = tuple(keys)
        self.ranges = {"brightness": brightness, "contrast": contrast, "saturation": saturation, "hue": hue}
        self.generator = generator

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if not self.training:
            return td
        b, _ = _check_bt(td, "ColorJitter")
        keys = _present(td, self.keys)
        if not keys:
            return td
        device = td.get(keys[0]).device
        params = sample_jitter_params(b, generator=self.generator, device="cpu", **self.ranges).to(device)
        # one permutation per call: vectorising per-row orders would need four passes per order
        order = torch.randperm(4, generator=self.generator).tolist()
        for key in keys:
            td.set(key, color_jitter(td.get(key), params[:, None, :], order))
        return td


class RandomShift(nn.Module):
    """Replicate-pad by ``pad`` pixels and randomly crop back: one offset per sub-trajectory, shared by
    all steps and all cameras (so the cameras stay consistent). Boxes are not shifted (as in VIOLA)."""

    def __init__(
        self, keys: Sequence[str] = IMAGE_KEYS, *, pad: int = 4, generator: torch.Generator | None = None
    ) -> None:
        super().__init__()
        if pad < 0:
            raise ValueError(f"pad must be >= 0, got {pad}")
        self.keys = tuple(keys)
        self.pad = pad
        self.generator = generator

    def sample_offsets(self, b: int) -> torch.Tensor:
        """``(B, 2)`` integer (dy, dx) offsets in ``[-pad, pad]``."""
        return torch.randint(-self.pad, self.pad + 1, (b, 2), generator=self.generator)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if not self.training or self.pad == 0:
            return td
        b, _ = _check_bt(td, "RandomShift")
        keys = _present(td, self.keys)
        if not keys:
            return td
        offsets = self.sample_offsets(b)
        for key in keys:
            td.set(key, shift_images(td.get(key), offsets))
        return td


def shift_images(images: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Shift ``(B, ..., H, W)`` images by per-row integer ``(dy, dx)`` offsets with edge replication.

    Equivalent to replicate padding followed by a crop at ``pad + offset``, done as one ``gather`` over
    the flattened pixels (any dtype, uint8 included, no float copy). Measured on 2 CPU cores, (16, 10)
    batches of 128 px: 5x faster than 4-D advanced indexing and faster than a per-row slicing loop.
    """
    b, h, w = images.shape[0], images.shape[-2], images.shape[-1]
    offsets = offsets.to(images.device)
    rows = (torch.arange(h, device=images.device)[None, :] + offsets[:, 0:1]).clamp_(0, h - 1)  # (B, H)
    cols = (torch.arange(w, device=images.device)[None, :] + offsets[:, 1:2]).clamp_(0, w - 1)  # (B, W)
    lin = (rows[:, :, None] * w + cols[:, None, :]).reshape(b, 1, h * w)
    flat = images.reshape(b, -1, h * w)
    return flat.gather(2, lin.expand(b, flat.shape[1], h * w)).reshape(images.shape)


def _random_like(x: torch.Tensor) -> torch.Tensor:
    """Uniform random values shaped like ``x``: 0-255 for uint8 (drawn as int64 words, about 10x faster
    than ``torch.randint`` on uint8), [0, 1) for floats."""
    if x.dtype != torch.uint8:
        return torch.rand(x.shape, dtype=x.dtype, device=x.device)
    n = x.numel()
    words = torch.empty((n + 7) // 8, dtype=torch.int64, device=x.device).random_(-(2**63), 2**63 - 1)
    return words.view(torch.uint8)[:n].view(x.shape)


class RandomErasing(nn.Module):
    """Random erasing per image (every step of every camera draws its own rectangle), random pixel values.

    Defaults follow VIOLA: p 0.5, area scale 0.02-0.05, aspect ratio 0.5-1.5 (log-uniform, as torchvision).
    """

    def __init__(
        self,
        keys: Sequence[str] = IMAGE_KEYS,
        *,
        p: float = 0.5,
        scale: tuple[float, float] = (0.02, 0.05),
        ratio: tuple[float, float] = (0.5, 1.5),
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be in [0, 1], got {p}")
        self.keys, self.p, self.scale, self.ratio = tuple(keys), p, scale, ratio
        self.generator = generator

    def erase_mask(self, n: int, h: int, w: int, device: torch.device) -> torch.Tensor:
        """``(n, H, W)`` bool: True inside each image's erased rectangle (all False if not erased)."""
        g = self.generator
        area = h * w * (self.scale[0] + (self.scale[1] - self.scale[0]) * torch.rand(n, generator=g))
        log_r = math.log(self.ratio[0]) + (math.log(self.ratio[1]) - math.log(self.ratio[0])) * torch.rand(
            n, generator=g
        )
        r = torch.exp(log_r)
        eh = torch.sqrt(area * r).round().clamp(1, h).long()
        ew = torch.sqrt(area / r).round().clamp(1, w).long()
        top = (torch.rand(n, generator=g) * (h - eh + 1).float()).long()
        left = (torch.rand(n, generator=g) * (w - ew + 1).float()).long()
        apply = torch.rand(n, generator=g) < self.p
        bounds = torch.stack((top, top + eh, left, left + ew), -1).to(device)
        ys = torch.arange(h, device=device)[None, :, None]
        xs = torch.arange(w, device=device)[None, None, :]
        inside = (
            (ys >= bounds[:, 0, None, None])
            & (ys < bounds[:, 1, None, None])
            & (xs >= bounds[:, 2, None, None])
            & (xs < bounds[:, 3, None, None])
        )
        return inside & apply.to(device)[:, None, None]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if not self.training or self.p == 0.0:
            return td
        _check_bt(td, "RandomErasing")
        for key in _present(td, self.keys):
            img = td.get(key)
            flat = img.reshape(-1, *img.shape[-3:])
            mask = self.erase_mask(flat.shape[0], flat.shape[-2], flat.shape[-1], img.device)[:, None]
            # only the images drawn for erasing (about p of them) are rewritten
            sel = mask.flatten(1).any(1).nonzero().squeeze(1)
            out = flat.clone()
            sub = out.index_select(0, sel)
            out.index_copy_(0, sel, torch.where(mask.index_select(0, sel), _random_like(sub), sub))
            td.set(key, out.reshape(img.shape))
        return td


class BoxNoise(nn.Module):
    """Noise on proposal boxes (pixels): ``"uniform"`` in ``[-scale, scale]`` (docs/model.md: +-1 px) or
    ``"gaussian"`` with std ``scale``; boxes are clamped to ``[0, image_size]``."""

    def __init__(
        self,
        key: str = "proposals",
        *,
        mode: str = "uniform",
        scale: float = 1.0,
        image_size: int | None = 128,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if mode not in ("uniform", "gaussian"):
            raise ValueError(f"BoxNoise mode must be 'uniform' or 'gaussian', got {mode!r}")
        self.key, self.mode, self.scale, self.image_size = key, mode, scale, image_size
        self.generator = generator

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if not self.training or self.key not in td.keys():
            return td
        boxes = td.get(self.key)
        if self.mode == "uniform":
            noise = (torch.rand(boxes.shape, generator=self.generator) * 2.0 - 1.0) * self.scale
        else:
            noise = torch.randn(boxes.shape, generator=self.generator) * self.scale
        out = boxes + noise.to(boxes.device, boxes.dtype)
        if self.image_size is not None:
            out = out.clamp(0.0, float(self.image_size))
        td.set(self.key, out)
        return td


def make_augmentation(
    *,
    shift: int = 4,
    random_erasing: bool = True,
    color_jitter: bool = False,
    box_noise: str | None = None,
    box_noise_scale: float = 1.0,
    image_keys: Sequence[str] = IMAGE_KEYS,
    box_key: str = "proposals",
    image_size: int | None = 128,
    seed: int | None = None,
) -> nn.Sequential:
    """Build the training augmentation pipeline (an ``nn.Sequential`` over TensorDicts).

    Order: colour jitter (off by default: the paper jittered offline per demonstration), shift, random
    erasing, box noise. ``seed`` makes the draws reproducible (one CPU generator shared by the stages).
    """
    gen = torch.Generator().manual_seed(seed) if seed is not None else None
    stages: list[nn.Module] = []
    if color_jitter:
        stages.append(ColorJitter(image_keys, generator=gen))
    if shift:
        stages.append(RandomShift(image_keys, pad=shift, generator=gen))
    if random_erasing:
        stages.append(RandomErasing(image_keys, generator=gen))
    if box_noise is not None:
        stages.append(
            BoxNoise(box_key, mode=box_noise, scale=box_noise_scale, image_size=image_size, generator=gen)
        )
    return nn.Sequential(*stages)
