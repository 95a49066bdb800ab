from __future__ import annotations

import torch
from tensordict import TensorDict

from viola_rl.modules import VIOLAConfig, make_viola_actor
from viola_rl.objectives import ViolaBCLoss

B, T, K, S = 2, 3, 4, 32


def tiny_batch() -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "agentview_image": torch.randint(0, 256, (B, T, 3, S, S), dtype=torch.uint8, generator=g),
            "robot0_eye_in_hand_image": torch.randint(
                0, 256, (B, T, 3, S, S), dtype=torch.uint8, generator=g
            ),
            "robot0_joint_pos": torch.randn(B, T, 7, generator=g),
            "robot0_gripper_qpos": torch.randn(B, T, 2, generator=g),
            "proposals": torch.tensor([2.0, 2.0, 20.0, 20.0]).expand(B, T, K, 4).clone(),
            "action": torch.rand(B, T, 4, generator=g) * 1.6 - 0.8,
            "mask": torch.tensor([[False, True, True], [True, True, True]]),
        },
        [B, T],
    )


def tiny_actor():
    cfg = VIOLAConfig(
        image_size=S, num_proposals=K, history=T, embed_dim=16, num_layers=1, num_heads=2, head_dim=8,
        ff_dim=32, mlp_dims=(64,), action_dim=4,
    )  # fmt: skip
    return make_viola_actor(cfg)


def test_loss_is_masked_mean_nll() -> None:
    torch.manual_seed(0)
    actor = tiny_actor().eval()
    loss_fn = ViolaBCLoss(actor)
    td = tiny_batch()
    out = loss_fn(td.clone())
    assert set(out.keys()) == {"loss_bc", "nll_last", "action_mse"}
    with torch.no_grad():
        nll = -actor.get_dist(td.clone()).log_prob(td["action"])
    torch.testing.assert_close(out["loss_bc"].detach(), nll[td["mask"]].mean())
    # the padded step's action does not matter
    td2 = td.clone()
    td2["action"][0, 0] = 0.99
    torch.testing.assert_close(loss_fn(td2)["loss_bc"], out["loss_bc"])
    # the expert action is read before the actor writes its own "action"
    assert torch.equal(td["action"], tiny_batch()["action"])


def test_loss_decreases_over_30_steps() -> None:
    torch.manual_seed(7)
    actor = tiny_actor()
    loss_fn = ViolaBCLoss(actor)
    opt = torch.optim.AdamW(actor.parameters(), lr=1e-3, weight_decay=1e-4)
    td = tiny_batch()
    losses = []
    for _ in range(30):
        loss = loss_fn(td.clone())["loss_bc"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(actor.parameters(), 10.0)
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-5:]) / 5 < sum(losses[:5]) / 5 - 1.0, losses
