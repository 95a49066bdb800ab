from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from viola_rl.modules import (
    GMM,
    BCRNNNet,
    BCRNNStepper,
    PolicyConfig,
    find_module,
    make_bc_actor,
    make_bc_rnn_actor,
    make_patch_actor,
    make_viola_actor,
    policy_config_class,
)

B, T, S = 2, 3, 32


def tiny(family: str = "viola", **kw) -> PolicyConfig:
    """A small config of ``family``: the sizes below that it has, and ``kw`` (checked by its class)."""
    cls = policy_config_class(family)
    base = dict(
        image_size=S, num_proposals=4, history=T, embed_dim=16, num_layers=1, num_heads=2, head_dim=8,
        ff_dim=32, mlp_dims=(32,), action_dim=4, rnn_hidden=16, rnn_layers=2, patch_grid=2,
    )  # fmt: skip
    return cls(**{**cls.own_values(base), **kw})


def batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "agentview_image": torch.randint(0, 256, (B, T, 3, S, S), dtype=torch.uint8, generator=g),
            "robot0_eye_in_hand_image": torch.randint(
                0, 256, (B, T, 3, S, S), dtype=torch.uint8, generator=g
            ),
            "robot0_joint_pos": torch.randn(B, T, 7, generator=g),
            "robot0_gripper_qpos": torch.randn(B, T, 2, generator=g),
            "proposals": torch.tensor([2.0, 2.0, 20.0, 20.0]).expand(B, T, 4, 4).clone(),
            "mask": torch.tensor([[False, True, True], [True, True, True]]),
        },
        [B, T],
    )


BUILDERS = {
    "viola": make_viola_actor,
    "patch": make_patch_actor,
    "bc": make_bc_actor,
    "bc_rnn": make_bc_rnn_actor,
}


@pytest.mark.parametrize("family", sorted(BUILDERS))
def test_actor_outputs_per_step_gmm(family) -> None:
    actor = BUILDERS[family](tiny(family))
    out = actor(batch())
    assert out["action"].shape == (B, T, 4)
    assert out["loc"].shape == out["scale"].shape == (B, T, 5, 4) and out["logits"].shape == (B, T, 5)
    dist = actor.get_dist(batch())
    assert isinstance(dist, GMM) and dist.batch_shape == (B, T)
    actor.eval()
    with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
        det = actor(batch())
    torch.testing.assert_close(
        det["action"], GMM(det["loc"], det["scale"], det["logits"]).deterministic_sample
    )


def test_patch_actor_ignores_proposals() -> None:
    actor = make_patch_actor(tiny("patch")).eval()
    td = batch()
    td2 = td.clone()
    td2["proposals"] += 5.0
    with torch.no_grad():
        torch.testing.assert_close(actor(td)["loc"], actor(td2)["loc"])
        del td2["proposals"]
        torch.testing.assert_close(actor(td)["loc"], actor(td2)["loc"])
    assert actor(batch()).get(("viola", "tokens")).shape[2] == 4 + 5  # 2 x 2 grid


def test_bc_uses_current_frame_only_and_rnn_uses_history() -> None:
    td = batch()
    td2 = td.clone()
    td2["robot0_joint_pos"][:, 1] += 3.0
    bc, rnn = make_bc_actor(tiny("bc")).eval(), make_bc_rnn_actor(tiny("bc_rnn")).eval()
    with torch.no_grad():
        torch.testing.assert_close(bc(td.clone())["loc"][:, 2], bc(td2.clone())["loc"][:, 2])
        assert not torch.allclose(rnn(td.clone())["loc"][:, 2], rnn(td2.clone())["loc"][:, 2])
        # padding at the start of row 0 does not reach its real steps
        td3 = td.clone()
        td3["robot0_joint_pos"][0, 0] += 3.0
        torch.testing.assert_close(rnn(td.clone())["loc"][0, 1:], rnn(td3)["loc"][0, 1:])


def test_bc_rnn_stepper_matches_window_and_resets() -> None:
    torch.manual_seed(0)
    actor = make_bc_rnn_actor(tiny("bc_rnn")).eval()
    td = batch()
    del td["mask"]
    net = find_module(actor, BCRNNNet)
    with torch.no_grad():
        full = net(*[td[k] for k in ("agentview_image", "robot0_eye_in_hand_image", "robot0_joint_pos",
                                      "robot0_gripper_qpos")])  # fmt: skip
        state = None
        for t in range(T):
            out, state = net.step(*[td[:, t][k] for k in ("agentview_image", "robot0_eye_in_hand_image",
                                                          "robot0_joint_pos", "robot0_gripper_qpos")], state)  # fmt: skip
        torch.testing.assert_close(out, full[:, -1], atol=1e-5, rtol=1e-5)
    stepper = BCRNNStepper(actor, horizon=2)
    a = stepper(td[:, 0], deterministic=True)
    assert a.shape == (B, 4)
    stepper(td[:, 1], deterministic=True)
    torch.testing.assert_close(stepper(td[:, 0], deterministic=True), a)  # state was reset after 2 steps


@pytest.mark.parametrize(
    "family,kw,match",
    [
        ("viola", {"image_size": 30}, "VIOLAConfig.image_size"),
        ("bc", {"image_size": 30}, "BCConfig.image_size"),
        ("viola", {"num_proposals": 0}, "VIOLAConfig.num_proposals"),
        ("viola", {"dropout": 1.5}, "VIOLAConfig.dropout"),
        ("patch", {"dropout": 1.5}, "VIOLAPatchConfig.dropout"),
        ("patch", {"patch_grid": 0}, "VIOLAPatchConfig.patch_grid"),
        ("viola", {"roi_impl": "fast"}, "'fast'"),
        ("viola", {"embed_dim": 12}, "12"),
        ("viola", {"mlp_dims": (32, -1)}, "VIOLAConfig.mlp_dims"),
        ("bc", {"mlp_dims": (32, -1)}, "BCConfig.mlp_dims"),
        ("bc", {"bc_trunk_depth": "layer3"}, "BCConfig.bc_trunk_depth"),
        ("bc_rnn", {"rnn_hidden": 0}, "BCRNNConfig.rnn_hidden"),
        ("bc_rnn", {"rnn_horizon": -2}, "BCRNNConfig.rnn_horizon"),
    ],
)
def test_config_validation_names_class_and_field(family, kw, match) -> None:
    with pytest.raises(ValueError, match=match):
        tiny(family, **kw)
