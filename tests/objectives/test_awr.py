"""AWRLoss on synthetic embeddings (no simulator)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from viola_rl.agents.online.common import _head_actor
from viola_rl.modules.actor_critic import make_value_net
from viola_rl.modules.encoder import EMBEDDING_KEY
from viola_rl.modules.gmm import GMM, GMMHead
from viola_rl.objectives.awr import AWRLoss

D, A = 6, 2


def _batch(
    emb: torch.Tensor, action: torch.Tensor, reward: torch.Tensor, terminated: torch.Tensor, k: int = 1
):
    b = emb.shape[0]
    return TensorDict(
        {
            EMBEDDING_KEY: emb,
            "action": action,
            "steps_to_next_obs": torch.full((b, 1), k),
            ("next", *EMBEDDING_KEY): emb.clone(),
            ("next", "reward"): reward[:, None],
            ("next", "terminated"): terminated[:, None],
            ("next", "done"): terminated[:, None],
            "mc_return": reward[:, None].clone(),  # every test episode ends at its next step
        },
        [b],
    )


def _loss(head: GMMHead, **kw) -> AWRLoss:
    return AWRLoss(_head_actor(head, A, None), make_value_net(D, (32,)), **kw)


def test_target_bootstraps_with_gamma_to_the_k_and_not_past_a_success():
    torch.manual_seed(0)
    loss = _loss(GMMHead(D, A, num_modes=2, hidden=(16,)), gamma=0.9, target="td")
    with torch.no_grad():  # V_target = 2 everywhere
        loss.target_value_network_params["module", "out", "weight"].zero_()
        loss.target_value_network_params["module", "out", "bias"].fill_(2.0)
    emb = torch.randn(4, D)
    td = _batch(
        emb,
        torch.zeros(4, A),
        torch.tensor([0.0, 0.5, 1.0, 0.0]),
        torch.tensor([False, False, True, False]),
        k=3,
    )
    torch.testing.assert_close(
        loss.value_target(td), torch.tensor([2 * 0.9**3, 0.5 + 2 * 0.9**3, 1.0, 2 * 0.9**3])
    )


def test_mc_target_is_the_stored_return():
    loss = _loss(GMMHead(D, A, num_modes=2, hidden=(16,)))
    td = _batch(torch.randn(3, D), torch.zeros(3, A), torch.zeros(3), torch.zeros(3, dtype=torch.bool))
    td.set("mc_return", torch.tensor([[0.2], [0.9], [0.0]]))
    torch.testing.assert_close(loss.value_target(td), torch.tensor([0.2, 0.9, 0.0]))
    with pytest.raises(KeyError, match="mc_return"):
        loss.value_target(td.exclude("mc_return"))
    with pytest.raises(ValueError, match="target"):
        _loss(GMMHead(D, A, num_modes=2, hidden=(16,)), target="gae")


@pytest.mark.parametrize("target", ["mc", "td"])
def test_training_moves_the_policy_to_the_actions_that_gained_value(target):
    """One state, two actions replayed equally often: +0.5 led to success (reward 1), -0.5 to failure (0).
    BC would keep both modes at half; AWR puts the policy's mass on the one with positive advantage."""
    torch.manual_seed(0)
    head = GMMHead(D, A, num_modes=2, hidden=(32,))
    loss = _loss(head, gamma=0.99, beta=0.5, target=target)
    n = 128
    emb = torch.randn(1, D).expand(n, D).clone()
    good = torch.arange(n) % 2 == 0
    action = torch.where(good[:, None], torch.full((n, A), 0.5), torch.full((n, A), -0.5))
    td = _batch(emb, action, good.float(), torch.ones(n, dtype=torch.bool))
    opt = torch.optim.Adam([*head.parameters(), *loss.value_network_params.values(True, True)], lr=3e-3)
    for _ in range(300):
        out = loss(td)
        opt.zero_grad()
        (out["loss_value"] + out["loss_actor"]).backward()
        opt.step()
    with torch.no_grad():
        v = loss._value(td[:1], loss.value_network_params)
        sample = GMM(*head(emb[:1].expand(2000, D))).sample()
    assert abs(float(v) - 0.5) < 0.1  # V(s) regresses to the mean outcome
    share_good = float((sample.mean(-1) > 0).float().mean())
    assert share_good > 0.85, share_good
    assert float(out["weight_max"]) <= 20.0 and 1.0 <= float(out["weight_ess"]) <= n


def test_bad_settings_are_rejected():
    head = GMMHead(D, A, num_modes=2, hidden=(16,))
    with pytest.raises(ValueError, match="beta"):
        _loss(head, beta=0.0)
    with pytest.raises(ValueError, match="flat batch"):
        _loss(head)(
            _batch(
                torch.randn(4, D), torch.zeros(4, A), torch.zeros(4), torch.zeros(4, dtype=torch.bool)
            ).reshape(2, 2)
        )


def test_a_common_shift_of_the_advantages_leaves_the_weights_alone():
    """Normalised advantages are centred before the clip: a value function that lags every return by the same
    amount (all advantages shifted up) gives the same weights, instead of clipping most of them to
    ``max_weight`` (where the weighted mean turns into plain BC on the batch)."""
    torch.manual_seed(0)
    loss = _loss(GMMHead(D, A, num_modes=2, hidden=(16,)), beta=0.5, max_weight=20.0)
    with torch.no_grad():  # V = 0 everywhere: the advantage is the stored return
        loss.value_network_params["module", "out", "weight"].zero_()
        loss.value_network_params["module", "out", "bias"].zero_()
    emb, action = torch.randn(64, D), torch.randn(64, A)
    returns = torch.rand(64)
    done = torch.zeros(64, dtype=torch.bool)
    low = loss(_batch(emb, action, returns, done))
    high = loss(_batch(emb, action, returns + 5.0, done))
    torch.testing.assert_close(high["loss_actor"], low["loss_actor"])
    torch.testing.assert_close(high["weight_ess"], low["weight_ess"])
    assert float(low["weight_ess"]) < 60  # the weights do differ between samples: the check can fail
