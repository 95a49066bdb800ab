"""The actor that steers the frozen BC mixture (SteeredGMMActorNet), its loss and its finetuner."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from tests.online.tiny import ONLINE, tiny_bc
from tests.online.tiny import BowlCritic as _BowlCritic
from viola_rl.agents.online import OnlineFinetuner
from viola_rl.agents.online.config import OnlineConfig
from viola_rl.modules.actor_critic import (
    IBRLPolicy,
    IBRLSelector,
    SteeredGMMActorNet,
    is_residual,
    is_steering,
    make_rl_actor,
)
from viola_rl.modules.encoder import EMBEDDING_KEY
from viola_rl.modules.gmm import GMM, GMMHead
from viola_rl.objectives.ibrl import IBRLLoss

D, A = 8, 3


def _two_mode_head(std_logit: float = -2.0) -> GMMHead:
    """Constant mixture: modes at -0.5 (weight 0.7) and +0.5 (weight 0.3) on every dim; std softplus(-2) ~ 0.127."""
    head = GMMHead(D, A, num_modes=2, hidden=(), min_std=1e-4)
    with torch.no_grad():
        head.out.weight.zero_()
        head.out.bias.copy_(torch.tensor([-0.55] * A + [0.55] * A + [std_logit] * 2 * A + [0.8473, 0.0]))
    return head


def _transitions(b: int) -> TensorDict:
    """A batch of b transitions with random embeddings and no reward (the bowl critic decides everything)."""
    return TensorDict(
        {
            EMBEDDING_KEY: torch.randn(b, D),
            "action": torch.zeros(b, A),
            "steps_to_next_obs": torch.ones(b, 1),
            ("next", *EMBEDDING_KEY): torch.randn(b, D),
            ("next", "reward"): torch.zeros(b, 1),
            ("next", "done"): torch.zeros(b, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(b, 1, dtype=torch.bool),
        },
        [b],
    )


def test_steered_actor_starts_as_the_bc_mixture_and_owns_none_of_its_weights():
    torch.manual_seed(0)
    head = _two_mode_head()
    actor = make_rl_actor(D, A, (32,), dropout=0.0, steer=head)
    net = actor.module
    assert isinstance(net, SteeredGMMActorNet) and is_steering(actor) and not is_residual(actor)
    assert net.bc_head is head and actor.in_keys == [EMBEDDING_KEY]
    assert not any(k.startswith("_bc_head") for k in net.state_dict())
    head_params = {id(p) for p in head.parameters()}
    assert head_params.isdisjoint(id(p) for p in net.parameters())
    emb = torch.randn(20000, D)
    with torch.no_grad():
        drawn, bc = net(emb), GMM(*head(emb)).sample()
    # the same mixture: component shares and spread within sampling error of the BC head's own draws
    assert abs(float((drawn[:, 0] > 0).float().mean()) - float((bc[:, 0] > 0).float().mean())) < 0.02
    neg, neg_bc = drawn[drawn[:, 0] < 0, 0], bc[bc[:, 0] < 0, 0]
    assert abs(float(neg.std()) - float(neg_bc.std())) < 0.01 and abs(float(neg.mean()) + 0.5) < 0.01
    # without sampling: the most probable component's mean, as the BC policy's deterministic action
    torch.testing.assert_close(net(emb[:5], sample=False), GMM(*head(emb[:5])).deterministic_sample)


def test_steering_is_bounded_by_its_shifts_whatever_the_weights():
    torch.manual_seed(1)
    head = _two_mode_head()
    net = SteeredGMMActorNet(D, head, (16,), dropout=0.0, shift=0.5, logit_shift=0.3)
    nn.init.normal_(net.out.weight, std=10.0)
    nn.init.normal_(net.out.bias, std=10.0)
    emb = torch.randn(500, D)
    loc, scale, logits, latent = net.steered_mixture(emb)
    base_loc, base_scale, base_logits = head(emb)
    assert (logits - base_logits).abs().max() <= 0.3 + 1e-6 and latent.abs().max() <= 0.5 + 1e-6
    assert latent.abs().max() > 0.4  # the weights do move it
    mean = net(emb, sample=False)
    # a logit shift of 0.3 cannot beat the 0.85 between the modes: always the heavier one, moved <= 0.5 std
    assert ((mean - base_loc[:, 0]).abs() <= 0.5 * base_scale[:, 0] + 1e-6).all()
    assert net(emb).abs().max() <= 1.0
    with pytest.raises(ValueError, match="shift"):
        SteeredGMMActorNet(D, head, shift=0.0)
    with pytest.raises(TypeError, match="GMMHead"):
        SteeredGMMActorNet(D, nn.Linear(2, 2))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not both"):
        make_rl_actor(D, A, steer=head, residual_scale=0.2)


def test_steering_loss_moves_weight_and_noise_toward_the_critics_peak_and_leaves_the_head():
    """The peak sits one std past the lighter mode (+0.5 + 0.127): the loss must shift the weights to that
    component (through the exact expectation over components) and its noise by up to ``shift`` std."""
    torch.manual_seed(2)
    head = _two_mode_head()
    head_before = {k: v.clone() for k, v in head.state_dict().items()}
    std = float(nn.functional.softplus(torch.tensor(-2.0))) + 1e-4
    center = torch.full((A,), 0.5 + std)
    actor = make_rl_actor(D, A, (32,), dropout=0.0, steer=head, steer_shift=1.0, steer_logit_shift=2.0)
    critic = TensorDictModule(
        _BowlCritic(center), in_keys=[EMBEDDING_KEY, "action"], out_keys=["state_action_value"]
    )
    loss = IBRLLoss(actor, critic, bootstrap="td3", bounds=(-1.0, 1.0), policy_noise=0.0)
    loss.make_value_estimator(gamma=0.99)
    assert loss.steering
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        params["module", "center"].data.copy_(center.expand(2, -1))
    opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-2)
    b = 64
    td = _transitions(b)
    first = None
    for _ in range(200):
        out = loss(td)
        first = float(out["loss_actor"]) if first is None else first
        opt.zero_grad()
        out["loss_actor"].backward()
        opt.step()
    assert float(out["loss_actor"]) < first
    with loss.actor_network_params.to_module(actor), torch.no_grad():
        _, _, logits, latent = actor.module.steered_mixture(td[EMBEDDING_KEY])
        mean = actor.module(td[EMBEDDING_KEY], sample=False)
    p_light = torch.softmax(logits, -1)[:, 1]
    assert float(p_light.min()) > 0.7  # from 0.3; the most a logit shift of 2 allows is 0.76
    torch.testing.assert_close(mean, center.expand(b, A), atol=0.02, rtol=0)
    assert float(latent[:, 1].min()) > 0.9  # the lighter component's noise moved by ~ one of its stds
    for k, v in head.state_dict().items():
        torch.testing.assert_close(v, head_before[k])


def test_policy_acts_with_the_steered_draw_and_samples_only_when_asked():
    torch.manual_seed(3)
    head = _two_mode_head()
    net = SteeredGMMActorNet(D, head, (16,), dropout=0.0)
    sel = IBRLSelector([_BowlCritic(torch.zeros(A)), _BowlCritic(torch.zeros(A))])
    enc = SimpleNamespace(in_keys=[])
    # exploring: the mixture's own sampling, with no sigma noise on top (it would leave the support)
    pol = IBRLPolicy(enc, head, net, sel, history=1, mode="rl", explore=True, sigma=0.5, il_sample=True)
    acted, chose_bc = pol.act(torch.zeros(4000, D))
    assert not chose_bc.any()
    assert abs(float((acted[:, 0] > 0).float().mean()) - 0.3) < 0.03  # the BC mixture's odds
    neg = acted[acted[:, 0] < 0, 0]
    assert abs(float(neg.std()) - 0.127) < 0.01  # the component's own spread, not sqrt(0.127^2 + 0.5^2)
    pol.rl_sample = False
    acted, _ = pol.act(torch.zeros(10, D))
    torch.testing.assert_close(acted, torch.full((10, A), -0.5), atol=1e-3, rtol=0)


def test_config_refuses_steering_with_what_it_cannot_run():
    OnlineConfig(steer_shift=1.0, bootstrap="td3")
    for bad in (
        dict(residual_scale=0.2),
        dict(actor_pretrain_steps=10),
        dict(actor_bc_alpha=2.5),
        dict(rl_proposal=False, il_samples=4),
    ):
        with pytest.raises(ValueError, match="steer_shift"):
            OnlineConfig(steer_shift=1.0, **bad)
    with pytest.raises(ValueError, match="steer_shift"):
        OnlineConfig(steer_shift=5.0)
    with pytest.raises(ValueError, match="steer_logit_shift"):
        OnlineConfig(steer_shift=1.0, steer_logit_shift=-1.0)


def test_steering_finetuner_starts_as_the_bc_policy_learns_and_saves_round_trip(demos, tmp_path):
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, steer_shift=1.0, bootstrap="td3", cql_alpha=1.0,
                         lr=1e-3, **ONLINE)  # fmt: skip
    net = ft.actor.module
    assert isinstance(net, SteeredGMMActorNet) and net.bc_head is ft.bc_head and ft.loss.steering
    policy = ft.make_policy(explore=False)
    assert policy.mode == "rl" and policy.rl_sample
    ft.load_demos()
    emb = ft.demo_buffer[:8]["viola", "embedding"]
    policy.rl_sample = False
    acted, _ = policy.act(emb)
    with torch.no_grad():
        torch.testing.assert_close(acted, GMM(*ft.bc_head(emb)).deterministic_sample.clamp(-1, 1))
    out_w = net.out.weight.detach().clone()
    metrics = [ft.update() for _ in range(5)]
    assert "cql_penalty" in metrics[-1] and not torch.equal(out_w, net.out.weight)
    ft.save(tmp_path / "ft")
    back = OnlineFinetuner.load(tmp_path / "ft")
    assert back.config.steer_shift == 1.0 and isinstance(back.actor.module, SteeredGMMActorNet)
    assert back.actor.module.bc_head is back.bc_head
    torch.testing.assert_close(back.actor.module.out.weight, net.out.weight)
    pol = back.make_policy(explore=False)
    back._set_predict_mode(pol, deterministic=True)
    assert not pol.rl_sample


def test_steering_targets_add_no_smoothing_noise():
    """The TD target bootstraps from the steered draw as it is (its component's own noise), whatever
    ``policy_noise`` says: with near-zero component spread, Q(s', a') is the bowl's value at a mode."""
    torch.manual_seed(4)
    head = _two_mode_head(std_logit=-20.0)  # std ~ 1e-4: draws sit on the modes (+-0.5 on every dim)
    actor = make_rl_actor(D, A, (16,), dropout=0.0, steer=head)
    critic = TensorDictModule(
        _BowlCritic(torch.zeros(A)), in_keys=[EMBEDDING_KEY, "action"], out_keys=["state_action_value"]
    )
    loss = IBRLLoss(actor, critic, bootstrap="td3", bounds=(-1.0, 1.0), policy_noise=0.5, noise_clip=0.5)
    loss.make_value_estimator(gamma=0.99)
    for params in (loss.qvalue_network_params, loss.target_qvalue_network_params):
        params["module", "center"].data.zero_()
    b = 32
    td = _transitions(b)
    out = loss(td)
    mode = torch.tanh(torch.tensor(0.55))  # |loc| on every dim
    expected = torch.full((b,), 0.99 * (5.0 - A * float(mode) ** 2))
    torch.testing.assert_close(out["target_value"], expected, atol=2e-3, rtol=0)  # smoothing: ~0.5
