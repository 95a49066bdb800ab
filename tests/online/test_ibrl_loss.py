"""IBRLLoss and the online modules on synthetic embeddings (no simulator)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from tests.online.tiny import BowlCritic as _BowlCritic
from viola_rl.modules.actor_critic import (
    IBRLSelector,
    QNet,
    ResidualActorNet,
    RLActorNet,
    is_residual,
    make_critic,
    make_rl_actor,
)
from viola_rl.modules.encoder import EMBEDDING_KEY
from viola_rl.objectives.ibrl import IBRLLoss

D, A, B = 8, 3, 6
GAMMA = 0.99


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
    from viola_rl.modules.actor_critic import GMMProposal
    from viola_rl.modules.gmm import GMM, GMMHead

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


def _residual_loss(center: torch.Tensor, bc_value: torch.Tensor, scale: float, bootstrap: str) -> IBRLLoss:
    """A residual actor whose output layer pushes its correction to +scale on every dimension."""
    actor = make_rl_actor(D, A, (16,), dropout=0.0, residual_scale=scale)
    nn.init.zeros_(actor.module.out.weight)
    nn.init.constant_(actor.module.out.bias, 20.0)  # tanh(20) = 1: correction = +scale exactly (float32)
    critic = TensorDictModule(
        _BowlCritic(center), in_keys=[EMBEDDING_KEY, "action"], out_keys=["state_action_value"]
    )
    bc = TensorDictModule(_ConstantAction(bc_value), in_keys=[EMBEDDING_KEY], out_keys=["bc_action"])
    loss = IBRLLoss(actor, critic, bc, bounds=(-1.0, 1.0), policy_noise=0.0, bootstrap=bootstrap)
    loss.make_value_estimator(gamma=GAMMA)
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        params["module", "center"].data.copy_(center.expand(2, -1))
    return loss


def test_residual_actor_starts_as_the_bc_proposal_and_stays_within_its_scale():
    torch.manual_seed(0)
    actor = make_rl_actor(D, A, (32, 32), dropout=0.0, residual_scale=0.2)
    assert isinstance(actor.module, ResidualActorNet) and is_residual(actor)
    assert actor.in_keys == [EMBEDDING_KEY, "bc_action"] and not is_residual(make_rl_actor(D, A, (8,)))
    emb, base = torch.randn(B, D), torch.rand(B, A) * 1.6 - 0.8
    torch.testing.assert_close(actor.module(emb, base), base)  # zero-initialised output layer
    nn.init.normal_(actor.module.out.weight, std=10.0)  # any weights: |a - base| <= scale, a in [-1, 1]
    out = actor.module(emb, base)
    assert (out - base).abs().max() <= 0.2 + 1e-6 and not torch.allclose(out, base)
    edge = actor.module(emb, torch.ones(B, A))
    assert edge.max() <= 1.0
    with pytest.raises(ValueError, match="scale"):
        ResidualActorNet(D, A, scale=0.0)


def test_residual_targets_correct_the_same_bc_draw_that_ibrl_compares_them_with():
    """At s' the two IBRL candidates are a_IL(s') and a_IL(s') + correction (not the correction alone)."""
    bc_value, scale = torch.tensor([0.5, -0.5, 0.1]), 0.2
    # the bowl's peak at a_IL + scale: the corrected proposal wins with Q = 5
    loss = _residual_loss(bc_value + scale, bc_value, scale, "ibrl")
    out = loss(_batch())
    assert float(out["bc_chosen_frac"]) == 0.0
    torch.testing.assert_close(out["target_value"], torch.full((B,), GAMMA**3 * 5.0))
    # the peak at a_IL: the uncorrected BC proposal wins (Q = 5) over the corrected one (5 - A * scale^2)
    out = _residual_loss(bc_value, bc_value, scale, "ibrl")(_batch())
    assert float(out["bc_chosen_frac"]) == 1.0
    torch.testing.assert_close(out["target_value"], torch.full((B,), GAMMA**3 * 5.0))
    # TD3-style residual RL bootstraps from the corrected proposal only
    out = _residual_loss(bc_value, bc_value, scale, "td3")(_batch())
    torch.testing.assert_close(out["target_value"], torch.full((B,), GAMMA**3 * (5.0 - A * scale**2)))
    assert "bc_action" not in loss.in_keys and ("next", "bc_action") not in loss.in_keys


def test_residual_actor_loss_moves_the_correction_toward_the_critics_peak():
    bc_value, scale = torch.zeros(A), 0.5
    center = torch.tensor([0.3, -0.3, 0.3])
    actor = make_rl_actor(D, A, (32,), dropout=0.0, residual_scale=scale)
    critic = TensorDictModule(
        _BowlCritic(center), in_keys=[EMBEDDING_KEY, "action"], out_keys=["state_action_value"]
    )
    bc = TensorDictModule(_ConstantAction(bc_value), in_keys=[EMBEDDING_KEY], out_keys=["bc_action"])
    loss = IBRLLoss(actor, critic, bc, bounds=(-1.0, 1.0), policy_noise=0.0)
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        params["module", "center"].data.copy_(center.expand(2, -1))
    opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-2)
    td = _batch()
    for _ in range(150):
        out = loss(td)
        opt.zero_grad()
        out["loss_actor"].backward()
        opt.step()
    with loss.actor_network_params.to_module(actor):
        got = actor(td.select(EMBEDDING_KEY).set("bc_action", bc_value.expand(B, A)))["action"]
    torch.testing.assert_close(got, center.expand(B, A), atol=0.03, rtol=0)


def test_cql_term_is_the_soft_max_over_other_actions_minus_the_data_value_and_calibrates_to_mc_return():
    center = torch.zeros(A)
    loss = _loss(center, torch.zeros(A))
    loss.cql_alpha, loss.cql_actions = 1.0, 8
    td = _batch()
    q_data = loss._q_all(td, loss.qvalue_network_params)  # (2 heads, B): 5 - |a - 0|^2
    # Cal-QL: with a return of 10 achieved from every state, every out-of-data value is raised to 10
    td.set("mc_return", torch.full((B, 1), 10.0))
    torch.testing.assert_close(loss.cql_penalty(td, q_data), (10.0 - q_data).sum(0))
    # without the bound: stored actions at the bowl's peak score above any other action (penalty < 0), actions
    # far from it below the soft maximum of random ones (penalty > 0)
    del td["mc_return"]
    td["action"] = torch.zeros(B, A)
    assert (loss.cql_penalty(td, loss._q_all(td, loss.qvalue_network_params)) < 0).all()
    td["action"] = torch.ones(B, A)
    assert (loss.cql_penalty(td, loss._q_all(td, loss.qvalue_network_params)) > 0).all()
    assert "mc_return" in loss.in_keys
    with pytest.raises(ValueError, match="cql_alpha"):
        IBRLLoss(_zero_actor(), make_critic(D, A, (8,)), bounds=(-1.0, 1.0), bootstrap="td3", cql_alpha=-1.0)


def test_cql_training_keeps_untried_actions_below_the_data_actions():
    """The same TD updates with and without the conservative term: with it, the critic scores uniform random
    actions lower relative to the stored ones."""
    gaps = {}
    for alpha in (0.0, 1.0):
        torch.manual_seed(0)
        actor, critic = make_rl_actor(D, A, (32,), dropout=0.0), make_critic(D, A, (64, 64))
        bc = TensorDictModule(
            _ConstantAction(torch.zeros(A)), in_keys=[EMBEDDING_KEY], out_keys=["bc_action"]
        )
        loss = IBRLLoss(actor, critic, bc, bounds=(-1.0, 1.0), cql_alpha=alpha)
        loss.make_value_estimator(gamma=GAMMA)
        opt = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3)
        td = _batch()
        td["next", "reward"][:] = 0.5
        td["action"] = torch.full((B, A), 0.5)
        for _ in range(200):
            out = loss(td)
            opt.zero_grad()
            out["loss_qvalue"].backward()
            opt.step()
        with torch.no_grad():
            q_data = loss._q_all(td, loss.qvalue_network_params).mean()
            rand = td.expand(64, B).clone()
            rand["action"] = torch.rand(64, B, A) * 2 - 1
            q_rand = loss._q_all(rand, loss.qvalue_network_params).mean()
        gaps[alpha] = float(q_data - q_rand)
        assert (float(out["cql_penalty"]) != 0.0) == (alpha > 0)
    assert gaps[1.0] > gaps[0.0] + 0.1, gaps


class _DrawnAction(nn.Module):
    """Test fixture: a BC 'policy' whose every call draws uniformly from a fixed set of actions."""

    def __init__(self, choices: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("choices", choices)

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        idx = torch.randint(len(self.choices), embedding.shape[:-1])
        return self.choices[idx]


def test_emaq_target_is_the_best_of_n_bc_draws_and_never_the_actor():
    """rl_proposal=False, il_samples=N: the bootstrap action at s' is the critic's best of N BC draws
    (EMaQ), however good the RL actor's proposal would score; there is no actor loss."""
    torch.manual_seed(0)
    center = torch.zeros(A)  # the zero RL proposal would sit on the peak: Q = 5
    choices = torch.stack([torch.full((A,), 0.9), torch.full((A,), 0.3), torch.full((A,), -0.6)])
    critic = TensorDictModule(
        _BowlCritic(center), in_keys=[EMBEDDING_KEY, "action"], out_keys=["state_action_value"]
    )
    bc = TensorDictModule(_DrawnAction(choices), in_keys=[EMBEDDING_KEY], out_keys=["bc_action"])

    def target(n: int, rl: bool) -> torch.Tensor:
        loss = IBRLLoss(_zero_actor(), critic, bc, bounds=(-1.0, 1.0), policy_noise=0.0,
                        il_samples=n, rl_proposal=rl)  # fmt: skip
        loss.make_value_estimator(gamma=GAMMA)
        for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
            params["module", "center"].data.copy_(center.expand(2, -1))
        out = loss(torch.cat([_batch() for _ in range(40)]))
        assert float(out["bc_chosen_frac"]) == (1.0 if not rl else 0.0)
        if not rl:
            assert float(out["loss_actor"]) == 0.0
        return out["target_value"] / GAMMA**3

    best = 5.0 - 3 * 0.3**2  # the draw nearest the peak
    many = target(40, rl=False)  # 40 draws of 3 choices: the best one is missed with p = (2/3)^40
    torch.testing.assert_close(many, torch.full_like(many, best))
    one = target(1, rl=False)  # one draw: each choice's value, about a third of the time each
    values = {round(5.0 - 3 * c**2, 4) for c in (0.9, 0.3, -0.6)}
    assert {round(float(v), 4) for v in one} == values
    assert float(one.mean()) < best - 0.3
    with_rl = target(4, rl=True)  # IBRL with 4 draws: the RL proposal on the peak wins
    torch.testing.assert_close(with_rl, torch.full_like(with_rl, 5.0))
    with pytest.raises(ValueError, match="il_samples"):
        IBRLLoss(_zero_actor(), critic, bc, bounds=(-1.0, 1.0), il_samples=0)
    with pytest.raises(ValueError, match="rl_proposal"):
        IBRLLoss(_zero_actor(), critic, bc, bounds=(-1.0, 1.0), rl_proposal=False, bootstrap="td3")


def test_cql_policy_actions_come_from_the_acting_policy():
    """The conservative term's policy half: the RL actor's proposals with an RL proposal, and with
    ``rl_proposal=False`` (the actor never acts nor learns) draws of the BC policy instead."""
    # bowl at 0: the zero RL proposal scores 5, the BC action at 0.8 scores 5 - 3 * 0.64
    center = torch.zeros(A)
    critic = TensorDictModule(
        _BowlCritic(center), in_keys=[EMBEDDING_KEY, "action"], out_keys=["state_action_value"]
    )
    bc = TensorDictModule(
        _ConstantAction(torch.full((A,), 0.8)), in_keys=[EMBEDDING_KEY], out_keys=["bc_action"]
    )
    td = _batch()
    td["mc_return"] = torch.full((B, 1), -100.0)  # no Cal-QL bound at play
    penalties = {}
    for rl in (True, False):
        loss = IBRLLoss(_zero_actor(), critic, bc, bounds=(-1.0, 1.0), policy_noise=0.0, rl_proposal=rl,
                        cql_alpha=1.0, cql_actions=4)  # fmt: skip
        for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
            params["module", "center"].data.copy_(center.expand(2, -1))
        torch.manual_seed(0)  # the same uniform actions in both
        penalties[rl] = loss.cql_penalty(td, torch.zeros(2, B))
    # the BC draws score below the actor's proposals at the bowl's peak: a smaller soft maximum
    assert (penalties[False] < penalties[True] - 0.1).all()
    q_bc = 5.0 - 3 * 0.8**2
    torch.manual_seed(0)
    q_rand = 5.0 - ((torch.rand(4, B, A) * 2 - 1) ** 2).sum(-1)  # (4, B): the same uniform draws
    expected = 2 * (
        torch.logsumexp(torch.cat([q_rand, torch.full((4, B), q_bc)]), 0) - torch.log(torch.tensor(8.0))
    )
    torch.testing.assert_close(penalties[False], expected)


def test_policy_without_rl_proposal_acts_with_the_critics_best_bc_draw():
    """IBRLPolicy(rl_proposal=False, il_samples=N): the action is one of the BC GMM's N draws, the one the
    selector scores highest; the RL actor is never consulted."""
    from viola_rl.modules.actor_critic import IBRLPolicy
    from viola_rl.modules.gmm import GMMHead

    torch.manual_seed(0)
    head = GMMHead(D, A, num_modes=2, hidden=(), min_std=1e-4)
    with torch.no_grad():  # two modes at -0.5 and +0.5 (every dim), equal weights, tiny std
        head.out.weight.zero_()
        head.out.bias.copy_(torch.tensor([-0.55] * A + [0.55] * A + [-20.0] * 2 * A + [0.0, 0.0]))
    sel = IBRLSelector([_BowlCritic(torch.full((A,), 0.5)), _BowlCritic(torch.full((A,), 0.5))])

    class _Boom(nn.Module):
        def forward(self, *args):  # noqa: ANN002
            raise AssertionError("the RL actor must not be consulted")

    enc = SimpleNamespace(in_keys=[])  # act() reads embeddings: no encoder runs
    pol = IBRLPolicy(enc, head, _Boom(), sel, history=1, il_sample=True, il_samples=8, rl_proposal=False)
    action, chose_bc = pol.act(torch.zeros(500, D))
    # 8 draws of two equally likely modes: the +0.5 mode (the critic's peak) is missed with p = 1/256
    assert float((action > 0).all(-1).float().mean()) > 0.97 and chose_bc.all()
    torch.testing.assert_close(action.abs(), torch.full_like(action, 0.5), atol=1e-3, rtol=0)
    single = IBRLPolicy(enc, head, _Boom(), sel, history=1, il_sample=True, il_samples=1, rl_proposal=False)
    share = float((single.act(torch.zeros(2000, D))[0] > 0).all(-1).float().mean())
    assert 0.45 < share < 0.55  # one draw: the BC policy's own odds


def test_target_policy_noise_past_a_bound_keeps_the_actor_gradient():
    """The actor loss's noisy action is clamped to the bounds with the gradient passed straight through: an
    action the noise pushed past a bound still tells the actor which way Q rises (a hard clamp gave 0)."""
    loss = IBRLLoss(_zero_actor(), make_critic(D, A, (16,)), None, bounds=(-1.0, 1.0), policy_noise=10.0, bootstrap="td3",
                    noise_clip=0.5)  # fmt: skip
    action = torch.full((64, A), 0.9, requires_grad=True)
    noisy = loss._noisy(action)
    assert float(noisy.max()) <= 1.0 and float(noisy.min()) >= -1.0
    assert bool((noisy == 1.0).any())  # most draws are +-0.5 here: about half land past 1 and are cut
    noisy.sum().backward()
    torch.testing.assert_close(action.grad, torch.ones_like(action))


def test_residual_actor_past_a_bound_can_be_pulled_back():
    """A BC draw at the bound plus a positive correction is cut to 1, and Q asking for a smaller action still
    reaches the correction's weights (a hard clamp left the actor stuck at the bound)."""
    actor = ResidualActorNet(D, A, (16,), dropout=0.0, scale=0.2)
    nn.init.constant_(actor.out.bias, 1.0)  # tanh(1) > 0: base 1 + correction > 1
    out = actor(torch.randn(4, D), torch.ones(4, A))
    torch.testing.assert_close(out, torch.ones(4, A))
    (out - 0.5).pow(2).sum().backward()  # minimise |a - 0.5|^2: pull the action down
    assert float(actor.out.bias.grad.abs().min()) > 0


def test_cql_term_in_bf16_matches_fp32_and_trains_the_critic():
    """``cql_autocast=torch.bfloat16``: the out-of-data Q values under bf16 autocast give the fp32 term to bf16
    rounding, and its gradient reaches every critic weight; the TD term stays fp32."""
    penalties, grads = {}, {}
    for dtype in (None, torch.bfloat16):
        torch.manual_seed(0)
        actor, critic = make_rl_actor(D, A, (32,), dropout=0.0), make_critic(D, A, (64, 64))
        bc = TensorDictModule(
            _ConstantAction(torch.zeros(A)), in_keys=[EMBEDDING_KEY], out_keys=["bc_action"]
        )
        loss = IBRLLoss(actor, critic, bc, bounds=(-1.0, 1.0), cql_alpha=1.0, cql_autocast=dtype)
        loss.make_value_estimator(gamma=GAMMA)
        td = _batch()
        torch.manual_seed(1)  # the same uniform and policy actions in both precisions
        q_data = loss._q_all(td, loss.qvalue_network_params)
        penalty = loss.cql_penalty(td, q_data)
        assert penalty.dtype == torch.float32
        penalty.sum().backward()
        penalties[dtype] = penalty.detach()
        grads[dtype] = torch.cat([p.grad.flatten() for p in loss.qvalue_network_params.values(True, True)])
    torch.testing.assert_close(penalties[torch.bfloat16], penalties[None], atol=0.05, rtol=0.02)
    assert not torch.equal(penalties[torch.bfloat16], penalties[None])  # it did run in bf16
    cos = torch.nn.functional.cosine_similarity(grads[torch.bfloat16], grads[None], dim=0)
    assert float(cos) > 0.98 and bool((grads[torch.bfloat16] != 0).any())
    with pytest.raises(ValueError, match="cql_autocast"):
        IBRLLoss(_zero_actor(), make_critic(D, A, (8,)), bounds=(-1.0, 1.0), bootstrap="td3",
                 cql_autocast=torch.float64)  # fmt: skip
