from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from viola_rl.data.augment import (
    BoxNoise,
    ColorJitter,
    RandomErasing,
    RandomShift,
    color_jitter,
    make_augmentation,
    sample_jitter_params,
    shift_images,
)


def _batch(b: int = 6, t: int = 4, h: int = 16, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    # a constant-over-time image per row, so time consistency is visible
    base = torch.randint(0, 256, (b, 1, 3, h, h), generator=g, dtype=torch.uint8).expand(b, t, 3, h, h)
    return TensorDict(
        {
            "agentview_image": base.clone(),
            "robot0_eye_in_hand_image": base.clone(),
            "proposals": torch.tensor([2.0, 3.0, 10.0, 12.0]).expand(b, t, 5, 4).clone(),
            "action": torch.zeros(b, t, 4),
        },
        batch_size=[b, t],
    )


def test_shift_same_across_time_and_cameras() -> None:
    td = _batch()
    before = td.clone()
    out = RandomShift(pad=4, generator=torch.Generator().manual_seed(0))(td)
    a, e = out["agentview_image"], out["robot0_eye_in_hand_image"]
    assert a.dtype == torch.uint8 and a.shape == before["agentview_image"].shape
    assert torch.equal(a, e), "both cameras get the same shift"
    assert (a == a[:, :1]).all(), "the shift is the same at every step"
    assert not torch.equal(a, before["agentview_image"])
    assert torch.equal(out["proposals"], before["proposals"]), "boxes are not shifted"


def test_shift_matches_replicate_pad_and_crop() -> None:
    x = torch.randint(0, 256, (3, 2, 3, 12, 12), dtype=torch.uint8)
    offsets = torch.tensor([[-4, 4], [0, 0], [3, -2]])
    got = shift_images(x, offsets)
    padded = torch.nn.functional.pad(x.float().flatten(0, 1), (4, 4, 4, 4), mode="replicate").view(
        3, 2, 3, 20, 20
    )
    for b, (dy, dx) in enumerate(offsets.tolist()):
        ref = padded[b, :, :, 4 + dy : 16 + dy, 4 + dx : 16 + dx].to(torch.uint8)
        assert torch.equal(got[b], ref)


def test_erasing_per_image_probability() -> None:
    td = _batch(b=50, t=8)
    before = td.clone()
    out = RandomErasing(generator=torch.Generator().manual_seed(1))(td)
    changed = (out["agentview_image"] != before["agentview_image"]).flatten(2).any(-1)  # (B, T)
    rate = changed.float().mean().item()
    assert 0.4 < rate < 0.6, rate
    # per image: not all steps of a row share the decision
    assert (changed.any(1) & ~changed.all(1)).any()
    cam2 = (out["robot0_eye_in_hand_image"] != before["robot0_eye_in_hand_image"]).flatten(2).any(-1)
    assert not torch.equal(changed, cam2)
    # erased area within scale bounds (random values may equal the original, hence the slack)
    frac = (out["agentview_image"] != before["agentview_image"]).any(2).flatten(2).float().mean(-1)[changed]
    assert frac.max() <= 0.05 + 0.02 and frac.min() >= 0.005


def test_jitter_consistent_across_time_and_cameras() -> None:
    td = _batch()
    before = td.clone()
    out = ColorJitter(generator=torch.Generator().manual_seed(2))(td)
    a = out["agentview_image"]
    assert (a == a[:, :1]).all()
    assert torch.equal(a, out["robot0_eye_in_hand_image"])
    assert not torch.equal(a, before["agentview_image"])
    assert a.dtype == torch.uint8


def test_jitter_identity_and_hue_roundtrip() -> None:
    x = torch.rand(2, 3, 8, 8)
    ident = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    assert torch.allclose(color_jitter(x, ident), x, atol=1e-5)
    # a full hue turn is the identity too
    assert torch.allclose(color_jitter(x, torch.tensor([[1.0, 1.0, 1.0, 1.0]])), x, atol=1e-5)
    p = sample_jitter_params(1000, generator=torch.Generator().manual_seed(0))
    assert p[:, :3].min() >= 0.7 and p[:, :3].max() <= 1.3 and p[:, 3].abs().max() <= 0.05


@pytest.mark.parametrize("mode", ["uniform", "gaussian"])
def test_box_noise(mode: str) -> None:
    td = _batch()
    before = td["proposals"].clone()
    out = BoxNoise(mode=mode, scale=1.0, generator=torch.Generator().manual_seed(3))(td)
    diff = out["proposals"] - before
    assert diff.abs().max() > 0
    if mode == "uniform":
        assert diff.abs().max() <= 1.0
    with pytest.raises(ValueError, match="uniform"):
        BoxNoise(mode="laplace")


def test_pipeline_and_eval_mode() -> None:
    aug = make_augmentation(random_erasing=True, box_noise="uniform", seed=0)
    td = _batch()
    before = td.clone()
    aug.eval()
    assert torch.equal(aug(td.clone())["agentview_image"], before["agentview_image"])
    aug.train()
    out = aug(td)
    assert out.shape == (6, 4) and not torch.equal(out["agentview_image"], before["agentview_image"])


def test_jitter_matches_torchvision() -> None:
    import torchvision.transforms.v2.functional as F

    x = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    params = torch.tensor([[1.2, 0.8, 1.25, 0.04]])
    ref = F.adjust_hue(F.adjust_saturation(F.adjust_contrast(F.adjust_brightness(x, 1.2), 0.8), 1.25), 0.04)
    assert torch.allclose(color_jitter(x, params, (0, 1, 2, 3)), ref, atol=1e-4)
