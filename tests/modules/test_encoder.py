from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from viola_rl.modules import ObjectCentricEncoder, VIOLAConfig, box_position_code

B, T, K, S = 2, 3, 4, 32


def tiny(**kw) -> VIOLAConfig:
    base = dict(
        image_size=S, num_proposals=K, history=T, embed_dim=16, num_layers=1, num_heads=2, head_dim=8,
        ff_dim=32, mlp_dims=(32,), action_dim=4,
    )  # fmt: skip
    base.update(kw)
    return VIOLAConfig(**base)


def batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(B, T, K, 2, generator=g) * 20
    return TensorDict(
        {
            "agentview_image": torch.randint(0, 256, (B, T, 3, S, S), dtype=torch.uint8, generator=g),
            "robot0_eye_in_hand_image": torch.randint(
                0, 256, (B, T, 3, S, S), dtype=torch.uint8, generator=g
            ),
            "robot0_joint_pos": torch.randn(B, T, 7, generator=g),
            "robot0_gripper_qpos": torch.randn(B, T, 2, generator=g),
            "proposals": torch.cat([xy, xy + 8], -1),
            "mask": torch.ones(B, T, dtype=torch.bool),
        },
        [B, T],
    )


def emb(enc: ObjectCentricEncoder, td: TensorDict) -> torch.Tensor:
    with torch.no_grad():
        return enc(td.clone()).get(("viola", "embedding"))


def test_shapes_and_contract() -> None:
    enc = ObjectCentricEncoder(tiny())
    out = enc(batch())
    assert out.get(("viola", "tokens")).shape == (B, T, K + 5, 16)
    assert out.get(("viola", "embedding")).shape == (B, T, 16)
    assert "proposals" in enc.in_keys and ("viola", "embedding") in enc.out_keys
    # the action token is the first token, a learned constant
    torch.testing.assert_close(out.get(("viola", "tokens"))[:, :, 0], enc.net.action_token.expand(B, T, 16))
    with pytest.raises(ValueError, match="image_size"):
        ObjectCentricEncoder(tiny(image_size=64))(batch())
    with pytest.raises(ValueError, match="num_proposals"):
        ObjectCentricEncoder(tiny(num_proposals=5))(batch())


def test_cached_path_equals_full_forward() -> None:
    torch.manual_seed(0)
    enc = ObjectCentricEncoder(tiny()).eval()
    td = batch()
    full = emb(enc, td)
    with torch.no_grad():
        frames = [enc.encode_frames(td[:, t]) for t in range(T)]  # one frame at a time, as when acting
        last = enc.aggregate(torch.stack(frames, dim=1), td["mask"])
    torch.testing.assert_close(last, full[:, -1], atol=1e-5, rtol=1e-5)


def test_block_causal_future_does_not_change_past() -> None:
    torch.manual_seed(0)
    enc = ObjectCentricEncoder(tiny()).eval()
    td = batch()
    td2 = td.clone()
    td2["agentview_image"][:, 2] = 255 - td2["agentview_image"][:, 2]
    td2["robot0_joint_pos"][:, 2] += 3.0
    e1, e2 = emb(enc, td), emb(enc, td2)
    torch.testing.assert_close(e1[:, :2], e2[:, :2])
    assert not torch.allclose(e1[:, 2], e2[:, 2])


def test_padding_does_not_change_real_steps() -> None:
    torch.manual_seed(0)
    enc = ObjectCentricEncoder(tiny()).eval()
    td = batch()
    td["mask"][:, 0] = False
    td2 = td.clone()
    td2["agentview_image"][:, 0] = 0
    td2["robot0_joint_pos"][:, 0] = 100.0
    e1, e2 = emb(enc, td), emb(enc, td2)
    torch.testing.assert_close(e1[:, 1:], e2[:, 1:])
    assert torch.isfinite(e1).all()
    td3 = td2.clone()
    del td3["mask"]
    assert not torch.allclose(emb(enc, td3)[:, 1:], e1[:, 1:])  # without the mask, step 0 is attended to


def test_ablation_switches() -> None:
    assert (
        ObjectCentricEncoder(tiny(region_visual=False, region_position=False))(batch())
        .get(("viola", "tokens"))
        .shape[2]
        == 5
    )
    enc = ObjectCentricEncoder(tiny(region_visual=False, region_position=False))
    assert "proposals" not in enc.in_keys
    # position only: region tokens are exactly the scaled box code
    enc = ObjectCentricEncoder(tiny(region_visual=False)).eval()
    td = batch()
    tokens = enc(td.clone()).get(("viola", "tokens"))
    torch.testing.assert_close(tokens[:, :, 2 : 2 + K], box_position_code(td["proposals"], S, 16))
    # visual only: the region token loses exactly the box code (same weights)
    torch.manual_seed(0)
    full = ObjectCentricEncoder(tiny()).eval()
    vis = ObjectCentricEncoder(tiny(region_position=False)).eval()
    missing = vis.load_state_dict(full.state_dict(), strict=False).unexpected_keys
    assert missing == ["net.regions.pos.scale"]
    with torch.no_grad():
        a, b = full.encode_frames(td), vis.encode_frames(td)
    code = box_position_code(td["proposals"], S, 16)
    torch.testing.assert_close(a[:, :, 2 : 2 + K] - b[:, :, 2 : 2 + K], code, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a[:, :, 6:], b[:, :, 6:])


def test_temporal_switches() -> None:
    torch.manual_seed(0)
    cfg = tiny()
    enc = ObjectCentricEncoder(cfg).eval()
    now = ObjectCentricEncoder(dataclasses.replace(cfg, temporal_window=False)).eval()
    now.load_state_dict(enc.state_dict())
    td = batch()
    td2 = td.clone()
    td2["robot0_joint_pos"][:, 0] += 3.0
    assert not torch.allclose(emb(enc, td)[:, 2], emb(enc, td2)[:, 2])
    torch.testing.assert_close(emb(now, td)[:, 1:], emb(now, td2)[:, 1:])  # current step only
    assert ObjectCentricEncoder(dataclasses.replace(cfg, temporal_code=False)).net.temporal is None
    assert enc.net.temporal is not None


def test_missing_proposals_raise_a_key_error_naming_the_env_transform() -> None:
    """The encoder never proposes boxes itself (the env's ProposalTransform does): without ``proposals`` a VIOLA
    encoder says so, and it takes no proposal module any more."""
    enc = ObjectCentricEncoder(tiny()).eval()
    assert not hasattr(enc, "proposal_module")
    td = batch()
    emb(enc, td)  # with proposals it runs
    del td["proposals"]
    with pytest.raises(KeyError, match="ProposalTransform"):
        emb(enc, td)
    fixed = TensorDictModule(lambda img: img, in_keys=["agentview_image"], out_keys=["proposals"])
    with pytest.raises(TypeError):
        ObjectCentricEncoder(tiny(), proposal_module=fixed)
    with pytest.raises(TypeError):  # nor positionally (that would have been read as fixed boxes)
        ObjectCentricEncoder(tiny(), fixed)


def test_proprio_norm_is_identity_until_set_and_checks_shapes():
    from viola_rl.modules import ProprioNorm

    norm = ProprioNorm(7, 2)
    j, g = torch.randn(5, 7), torch.rand(5, 2)
    out_j, out_g = norm(j, g)
    torch.testing.assert_close(out_j, j)
    torch.testing.assert_close(out_g, g)
    stats = {"joint_mean": torch.ones(7), "joint_std": torch.full((7,), 2.0),
             "gripper_mean": torch.zeros(2), "gripper_std": torch.zeros(2)}  # fmt: skip
    norm.set_stats(stats)
    out_j, out_g = norm(j, g)
    torch.testing.assert_close(out_j, (j - 1) / 2)
    torch.testing.assert_close(out_g, g / 1e-3)  # a constant dimension is floored, not divided by zero
    with pytest.raises(ValueError, match="gripper_std.*expected shape \\(2,\\)"):
        norm.set_stats({**stats, "gripper_std": torch.ones(3)})
    with pytest.raises(KeyError, match="joint_std"):
        norm.set_stats({k: v for k, v in stats.items() if k != "joint_std"})
