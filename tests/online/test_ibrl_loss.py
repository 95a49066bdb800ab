"""IBRLLoss and the online modules on synthetic embeddings (no simulator)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from viola_rl.modules.encoder import EMBEDDING_KEY
from viola_rl.modules.online import IBRLSelector, QNet, RLActorNet, make_critic, make_rl_actor
from viola_rl.objectives.ibrl import IBRLLoss

D, A, B = 8, 3, 6
GAMMA = 0.99


class _BowlCritic(nn.Module):
    """Test fixture: Q(s, a) = 5 - |a - center|^2, so the proposal nearest ``center`` wins."""

    def __init__(self, center: torch.Tensor) -> None:
        super().__init__()
        self.center = nn.Parameter(center.clone())

    def forward(self, embedding: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return 5.0 - ((action - self.center) ** 2).sum(-1, keepdim=True)


class _ConstantAction(nn.Module):
    def __init__(self, value: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("value", value)

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        return self.value.expand(*embedding.shape[:-1], -1)


def _zero_actor() -> TensorDictModule:
    actor = make_rl_actor(D, A, (16,), dropout=0.0)
    nn.init.zeros_(actor.module.out.weight)
    nn.init.zeros_(actor.module.out.bias)  # tanh(0) = 0: the RL proposal is exactly 0
    return actor


def _batch() -> TensorDict:
    return TensorDict(
        {
            EMBEDDING_KEY: torch.randn(B, D),
            "action": torch.rand(B, A) * 2 - 1,
            "steps_to_next_obs": torch.full((B, 1), 3),
            ("next", *EMBEDDING_KEY): torch.randn(B, D),
            ("next", "reward"): torch.zeros(B, 1),
            ("next", "done"): torch.zeros(B, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(B, 1, dtype=torch.bool),
        },
        [B],
    )


def _loss(center: torch.Tensor, bc_value: torch.Tensor, bootstrap: str = "ibrl") -> IBRLLoss:
    critic = TensorDictModule(
        _BowlCritic(center), in_keys=[EMBEDDING_KEY, "action"], out_keys=["state_action_value"]
    )
    bc = TensorDictModule(_ConstantAction(bc_value), in_keys=[EMBEDDING_KEY], out_keys=["bc_action"])
    loss = IBRLLoss(_zero_actor(), critic, bc, bounds=(-1.0, 1.0), policy_noise=0.0, bootstrap=bootstrap)
    loss.make_value_estimator(gamma=GAMMA)
    # TD3Loss re-draws the parameters of the duplicated heads: put the known bowl centre back in both
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        params["module", "center"].data.copy_(center.expand(2, -1))
    return loss


def test_target_bootstraps_from_bc_proposal_when_it_scores_higher():
    bc_action = torch.tensor([0.5, -0.5, 0.9])
    loss = _loss(center=bc_action, bc_value=bc_action)  # IL proposal sits on the peak: Q = 5
    out = loss(_batch())
    assert float(out["bc_chosen_frac"]) == 1.0
    torch.testing.assert_close(out["target_value"], torch.full((B,), GAMMA**3 * 5.0))
    # TD3's target (RL proposal only) is lower: 5 - |0 - c|^2
    td3 = _loss(center=bc_action, bc_value=bc_action, bootstrap="td3")(_batch())
    expected = GAMMA**3 * (5.0 - float((bc_action**2).sum()))
    torch.testing.assert_close(td3["target_value"], torch.full((B,), expected))


def test_target_bootstraps_from_rl_proposal_when_it_scores_higher():
    loss = _loss(center=torch.zeros(A), bc_value=torch.full((A,), 0.9))  # RL proposal (0) on the peak
    out = loss(_batch())
    assert float(out["bc_chosen_frac"]) == 0.0
    torch.testing.assert_close(out["target_value"], torch.full((B,), GAMMA**3 * 5.0))


def test_terminated_transitions_do_not_bootstrap_and_reward_counts():
    loss = _loss(center=torch.zeros(A), bc_value=torch.zeros(A))
    td = _batch()
    td["next", "terminated"][:3] = True
    td["next", "reward"][:3] = 1.0
    out = loss(td)
    torch.testing.assert_close(out["target_value"][:3], torch.ones(3))
    torch.testing.assert_close(out["target_value"][3:], torch.full((B - 3,), GAMMA**3 * 5.0))


def test_selector_picks_argmax_of_min_over_heads():
    heads = [_BowlCritic(torch.zeros(A)), _BowlCritic(torch.full((A,), 0.2))]
    sel = IBRLSelector(heads)
    proposals = torch.stack([torch.full((B, A), 0.9), torch.zeros(B, A)])  # (C=2, B, A)
    action, idx, scores = sel(torch.randn(B, D), proposals)
    assert (idx == 1).all() and torch.equal(action, proposals[1])
    assert scores.shape == (2, B)


def test_real_networks_update_changes_critic_and_actor():
    torch.manual_seed(0)
    actor, critic = make_rl_actor(D, A, (32, 32)), make_critic(D, A, (32, 32))
    assert isinstance(actor.module, RLActorNet) and isinstance(critic.module, QNet)
    assert any(isinstance(m, nn.LayerNorm) for m in critic.module.modules())
    assert any(isinstance(m, nn.Dropout) and m.p == 0.5 for m in actor.module.modules())
    bc = TensorDictModule(_ConstantAction(torch.zeros(A)), in_keys=[EMBEDDING_KEY], out_keys=["bc_action"])
    loss = IBRLLoss(actor, critic, bc, bounds=(-1.0, 1.0))
    loss.make_value_estimator(gamma=GAMMA)
    before = loss.qvalue_network_params.clone()
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
    td = _batch()
    td["next", "reward"][:] = 1.0
    for _ in range(3):
        out = loss(td)
        opt.zero_grad()
        (out["loss_qvalue"] + out["loss_actor"]).backward()
        opt.step()
    diff = (loss.qvalue_network_params - before).abs().sum().values(True, True)
    assert sum(float(d.detach()) for d in diff) > 0
    assert loss.qvalue_network_params.shape[0] == 2  # twin heads, independently initialised
    w = loss.qvalue_network_params["module", "out", "weight"]
    assert not torch.equal(w[0], w[1])


def test_bad_bootstrap_name_is_rejected():
    with pytest.raises(ValueError, match="bootstrap"):
        _loss(torch.zeros(A), torch.zeros(A), bootstrap="greedy")


def test_gmm_proposal_samples_the_mixture_or_takes_its_mode():
    """IBRL's BC proposal: ``sample=True`` draws components with the mixture's weights (the way the BC policy
    acts), ``sample=False`` is always the most probable component's mean."""
    from viola_rl.modules.gmm import GMM, GMMHead
    from viola_rl.modules.online import GMMProposal

    head = GMMHead(3, 2, num_modes=2, hidden=(), min_std=1e-4)
    with torch.no_grad():  # constant output: modes at -0.5 and +0.5 with weights 0.3 / 0.7, tiny std
        head.out.weight.zero_()
        head.out.bias.copy_(torch.tensor([-0.55, -0.55, 0.55, 0.55, -20, -20, -20, -20, 0.0, 0.8473]))
    emb = torch.zeros(4000, 3)
    mode = GMMProposal(head, sample=False)(emb)
    torch.testing.assert_close(mode, GMM(*head(emb)).deterministic_sample)
    assert (mode > 0).all()  # the heavier component's mean (tanh(0.55) = 0.5)
    drawn = GMMProposal(head, sample=True)(emb)
    share_positive = float((drawn[:, 0] > 0).float().mean())
    assert abs(share_positive - 0.7) < 0.03, share_positive
    assert drawn.abs().max() <= 1.0
