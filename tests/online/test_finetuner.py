"""OnlineFinetuner on the real Sorting env (32 px, horizon 10, one in-process collector worker)."""

from __future__ import annotations

import pytest
import torch

from tests.online.tiny import ONLINE, tiny_bc, tiny_viola_bc
from viola_rl.agents.imitation import ImitationAgent
from viola_rl.agents.online import OnlineFinetuner
from viola_rl.hardware import autocast_dtype
from viola_rl.modules.encoder import ObjectCentricEncoder
from viola_rl.modules.policies import find_module


def test_encoder_is_shared_with_the_bc_actor(demos):
    bc = tiny_bc()
    ft = OnlineFinetuner(bc, dataset=demos, finetune_encoder=True, **ONLINE)
    enc = find_module(bc.policy, ObjectCentricEncoder)
    assert ft.encoder is enc and ft.make_policy().encoder is enc
    assert ft.loss.feature_network.encoder is enc
    assert ft.bc_proposal.module.head is bc.head
    bc_ids = {id(p) for p in bc.policy.parameters()}
    assert {id(p) for p in ft.encoder.parameters()} <= bc_ids
    enc_opt = {id(p) for g in ft.optimizers["encoder"].param_groups for p in g["params"]}
    assert (
        enc_opt
        and enc_opt <= bc_ids
        and ft.optimizers["encoder"].param_groups[0]["lr"] == ft.config.encoder_lr
    )
    frozen = OnlineFinetuner(bc, dataset=demos, **ONLINE)
    assert (
        not any(p.requires_grad for p in frozen.encoder.parameters()) and "encoder" not in frozen.optimizers
    )


@pytest.mark.slow  # ~90 s: real env steps, two agent builds
def test_learn_updates_critic_then_kill_and_resume_restores_buffer(demos, tmp_path):
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, **ONLINE)
    assert ft.load_demos() == 21 and len(ft.demo_buffer) == 21
    critic0 = ft.loss.qvalue_network_params.clone()

    class Killed(Exception):
        pass

    def kill(agent, metrics):
        if agent.frames >= 16:
            raise Killed

    with pytest.raises(Killed):
        ft.learn(40, progress_bar=False, callback=kill, checkpoint_dir=tmp_path / "ck", checkpoint_every=8)
    assert ft.frames == 16 and ft.updates == 8 and ft.episodes >= 1
    moved = (ft.loss.qvalue_network_params - critic0).abs().sum().values(True, True)
    assert sum(float(d.detach()) for d in moved) > 0
    online = ft.replay.online_buffer
    saved = online[: len(online)].clone()

    ft2 = OnlineFinetuner.load(tmp_path / "ck")
    assert ft2.frames == 16 and ft2.updates == 8
    assert len(ft2.demo_buffer) == 21 and len(ft2.replay.online_buffer) == len(online)
    restored = ft2.replay.online_buffer[: len(online)]
    torch.testing.assert_close(restored["viola", "embedding"], saved["viola", "embedding"])
    torch.testing.assert_close(ft2.loss.qvalue_network_params["module", "out", "weight"],
                               ft.loss.qvalue_network_params["module", "out", "weight"])  # fmt: skip
    ft2.learn(24, progress_bar=False)
    assert ft2.frames == 24 and ft2.updates == 12
    assert len(ft2.replay.online_buffer) >= len(online)


@pytest.mark.slow  # ~25 s: two env worker processes
def test_two_worker_collector_takes_updated_weights(demos):
    """The MultiSyncCollector path (atomic weight sync): updates run and each batch comes from the workers."""
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, **{**ONLINE, "num_workers": 2})
    policy = ft.make_policy(explore=True)
    collector = ft._make_collector(policy, 32)
    try:
        scheme = collector._weight_sync_schemes["policy"]
        assert scheme.atomic is True, "workers must act with private weight copies"
    finally:
        collector.shutdown()
    updates = []
    ft.learn(32, progress_bar=False, callback=lambda agent, m: updates.append(agent.updates))
    assert ft.frames == 32 and ft.updates == 16
    assert updates == [4, 8, 12, 16]  # 4 batches of 8 frames from the workers, UTD 0.5 after each


def test_parallel_evaluator_scores_a_finetuner_and_keys_results_by_its_weights(demos, tmp_path):
    """examples/online_finetune.py evaluates fine-tuned agents with the resumable evaluator: the results file
    records the online configuration, and a change of the RL actor (the BC weights untouched) is a new model,
    so the results of two fine-tuned models never share a file."""
    from viola_rl.evaluation.parallel import evaluate_parallel
    from viola_rl.evaluation.results import ResultsFile, model_record

    ft = OnlineFinetuner(tiny_bc(), dataset=demos, **ONLINE)
    path = tmp_path / "after.jsonl"
    summary = evaluate_parallel(
        ft, "sorting", ["canonical"], [0], 2, results_path=path, num_workers=1, horizon=4, deterministic=True
    )
    rf = ResultsFile(path)
    assert [(r["episode"], r["length"]) for r in rf.episodes] == [(0, 4), (1, 4)]
    assert rf.header["online_config"]["method"] == "ibrl" and rf.header["method"] == "VIOLA-Patch + ibrl"
    assert summary["variants"]["canonical"]["episodes_per_run"] == {"0": 2}
    sha = rf.header["model_sha256"]
    assert model_record(ft)["model_sha256"] == sha  # the same weights hash the same
    with torch.no_grad():
        next(ft.actor.parameters()).add_(1.0)
    assert model_record(ft)["model_sha256"] != sha
    with pytest.raises(ValueError, match="holds results of model_sha256"):
        evaluate_parallel(ft, "sorting", ["canonical"], [0], 2, results_path=path, num_workers=1, horizon=4)


def test_il_proposal_setting_reaches_the_target_and_the_acting_policy(demos):
    """``il_proposal`` decides the BC proposal both in the TD target (the loss's module) and when acting."""
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, **ONLINE)
    assert ft.config.il_proposal == "sample"
    assert ft.loss.bc_proposal is ft.bc_proposal and ft.bc_proposal.module.sample
    assert ft.make_policy().il_sample
    greedy = OnlineFinetuner(tiny_bc(), dataset=demos, il_proposal="mode", **ONLINE)
    assert not greedy.bc_proposal.module.sample and not greedy.make_policy().il_sample
    with pytest.raises(ValueError, match="il_proposal"):
        OnlineFinetuner(tiny_bc(), dataset=demos, il_proposal="mean", **ONLINE)


def test_warm_start_fits_the_actor_to_the_demos_and_runs_once(demos, tmp_path):
    """IBRL warm start: the RL actor's error on the demo actions falls, the target actor is the fitted actor,
    the critic moved, the selector scores with the new target critic; a saved and reloaded agent skips it."""
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, actor_pretrain_steps=150, critic_pretrain_steps=5, lr=1e-3,
                         actor_dropout=0.0, **{**ONLINE, "hidden": (64, 64)})  # fmt: skip
    ft.load_demos()
    demo = ft.demo_buffer[: len(ft.demo_buffer)]

    def actor_mse() -> float:
        ft.actor.eval()
        with torch.no_grad():
            err = (ft.actor.module(demo["viola", "embedding"]) - demo["action"].clamp(-1, 1)).pow(2).sum(-1)
        ft.actor.train()
        return float(err.mean())

    before, critic0 = actor_mse(), ft.loss.qvalue_network_params.clone()
    metrics = ft.warm_start()
    assert metrics["actor_steps"] == 150 and metrics["critic_steps"] == 5
    # the synthetic demos' images barely differ, so the best the actor can do is their mean action
    best_constant = float(demo["action"].clamp(-1, 1).var(0, unbiased=False).sum())
    assert actor_mse() < min(before, 1.1 * best_constant), (before, best_constant)
    for k, v in ft.loss.actor_network_params.items(True, True):
        torch.testing.assert_close(ft.loss.target_actor_network_params[k], v.detach())
    moved = (ft.loss.qvalue_network_params - critic0).abs().sum().values(True, True)
    assert sum(float(d.detach()) for d in moved) > 0
    target_q = ft.loss.target_qvalue_network_params
    torch.testing.assert_close(
        ft.selector.critics[0].out.weight, target_q["module", "out", "weight"][0].detach()
    )
    ft.save(tmp_path / "ck")
    again = OnlineFinetuner.load(tmp_path / "ck")
    assert again.pretrain_metrics == metrics
    weights = again.loss.actor_network_params.clone()
    again.warm_start = None  # learn() must not call it again (it would fail here)
    assert again.pretrain_metrics is not None and again.frames == 0
    assert (again.loss.actor_network_params == weights).all()


def test_finetuner_proposes_boxes_the_way_the_bc_agent_does():
    """Online acting must see the proposals the policy was trained on: for 64 px frames the shipped RPN runs
    on upsampled frames (as ``viola-rl propose`` did for the demos). A bare RPN on the small frames gave other
    boxes, and the cpu Sorting policy then failed all of its online episodes."""
    from tensordict import TensorDict

    from viola_rl.proposals.rpn import pretrained_proposals

    torch.manual_seed(0)
    bc = ImitationAgent("sorting", None, preset="quick", logger=None, policy="viola", image_size=64, num_proposals=6,
               embed_dim=16, num_layers=1, num_heads=2, head_dim=8, ff_dim=32, mlp_dims=(32,), history=2)  # fmt: skip
    ft = OnlineFinetuner(bc, **ONLINE)
    assert ft.proposal_module is bc.get_proposal_module()
    frames = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8)
    got = ft.proposal_module(TensorDict({"agentview_image": frames}, batch_size=[3])).get("proposals")
    want, _ = pretrained_proposals(64, 6)(frames)
    torch.testing.assert_close(got, want)
    assert got.shape == (3, 6, 4)


def test_viola_finetuner_collects_with_proposals_from_the_env(viola_demos):
    """The acting policy never proposes boxes: the collector's env carries a ProposalTransform with the BC
    agent's own proposal module, so every collected TensorDict (reset and next included) holds ``proposals``
    (the boxes the BC agent would propose itself), the policy acts on them and the episodes reach the replay."""
    from tensordict import TensorDict

    from viola_rl.envs import ProposalTransform

    bc = tiny_viola_bc()
    ft = OnlineFinetuner(bc, dataset=viola_demos, **ONLINE)
    assert bc.uses_proposals and ft.proposal_module is bc.get_proposal_module()
    policy = ft.make_policy(explore=True)
    assert not hasattr(policy, "proposal_module")
    collector = ft._make_collector(policy, 16)
    try:
        (transform,) = [t for t in collector.env.transform if isinstance(t, ProposalTransform)]
        assert transform.proposal_module is bc.get_proposal_module() and transform.k == 4
        batch = next(iter(collector)).reshape(-1)
    finally:
        collector.shutdown()
    assert batch["proposals"].shape == (8, 4, 4) and batch["next", "proposals"].shape == (8, 4, 4)
    assert batch["action"].shape == (8, 4) and batch["action"].abs().max() <= 1
    with torch.no_grad():
        want = bc.get_proposal_module()(TensorDict({"agentview_image": batch["agentview_image"]}, [8]))
    torch.testing.assert_close(batch["proposals"], want["proposals"])
    obs = batch[:2].select(*ft.encoder.in_keys, "is_init").exclude("proposals")
    with pytest.raises(KeyError, match="ProposalTransform"):
        policy(obs)
    ft.learn(16, progress_bar=False)  # horizon 10: one whole episode, the last frame's proposals from "next"
    assert ft.episodes >= 1 and len(ft.replay.online_buffer) >= 10 and ft.updates == 8


def test_collector_env_with_proposals_pickles_into_workers():
    """``num_workers > 1`` spawns the envs: the ``functools.partial`` of ``make_collector_env`` carries the
    proposal module (as the evaluation's worker envs do) and rebuilds the transformed env after pickling."""
    import functools
    import pickle

    from viola_rl.agents.online import make_collector_env
    from viola_rl.envs import ProposalTransform

    bc = tiny_viola_bc()
    keys = ("robot0_joint_pos", "robot0_gripper_qpos")
    fn = functools.partial(make_collector_env, "sorting", "canonical", 32, 10, 0, keys, "fast",
                           bc.get_proposal_module(), 4)  # fmt: skip
    env = pickle.loads(pickle.dumps(fn))()
    try:
        assert any(isinstance(t, ProposalTransform) for t in env.transform)
        td = env.reset()
        assert td["proposals"].shape == (4, 4) and td["proposal_scores"].shape == (4,) and td["is_init"].all()
        assert env.rand_step(td)["next", "proposals"].shape == (4, 4)
    finally:
        env.close()
    with pytest.raises(ValueError, match="num_proposals"):
        make_collector_env("sorting", "canonical", 32, 10, 0, keys, "fast", bc.get_proposal_module())


@pytest.mark.slow  # ~30 s: two env worker processes
def test_two_worker_collector_proposes_in_the_workers(viola_demos):
    """The MultiSyncCollector path with a VIOLA policy: the spawned workers' envs propose the boxes."""
    ft = OnlineFinetuner(tiny_viola_bc(), dataset=viola_demos, **{**ONLINE, "num_workers": 2})
    ft.learn(24, progress_bar=False)
    assert ft.frames == 24 and ft.episodes >= 1


def test_td3_bc_actor_loss_keeps_the_actor_on_the_demo_actions(demos):
    """With ``actor_bc_alpha`` the actor's update adds TD3+BC's MSE to the demo actions (on its own demo batch),
    and the Q term is scaled by 1 / mean|Q|: the same updates leave the actor nearer the demos than IBRL's."""
    errors = {}
    for alpha in (None, 0.05):
        torch.manual_seed(0)
        ft = OnlineFinetuner(tiny_bc(), dataset=demos, actor_bc_alpha=alpha, lr=1e-3, actor_dropout=0.0,
                             **{**ONLINE, "hidden": (64, 64)})  # fmt: skip
        ft.load_demos()
        metrics = [ft.update() for _ in range(30)]
        assert ("actor_bc_mse" in metrics[-1]) == (alpha is not None)
        demo = ft.demo_buffer[: len(ft.demo_buffer)]
        with torch.no_grad():
            pred = ft.actor.module(demo["viola", "embedding"])
        errors[alpha] = float((pred - demo["action"].clamp(-1, 1)).pow(2).mean())
    assert errors[0.05] < errors[None], errors
    with pytest.raises(ValueError, match="actor_bc_alpha"):
        OnlineFinetuner(tiny_bc(), dataset=demos, actor_bc_alpha=0.0, **ONLINE)


def test_collector_envs_warm_up_like_the_evaluator():
    """Online episodes start the way evaluation episodes do (5 zero-motion steps, gripper open)."""
    from viola_rl.agents.online import make_collector_env
    from viola_rl.evaluation.engine import WARMUP_STEPS

    env = make_collector_env("sorting", "canonical", 32, 10, 0, ("robot0_joint_pos", "robot0_gripper_qpos"))
    try:
        env.reset()
        assert env.base_env.warmup_steps == WARMUP_STEPS == 5
        assert env.base_env.task_env._step == WARMUP_STEPS and env.base_env.horizon == 10 + WARMUP_STEPS
    finally:
        env.close()


def test_residual_finetuner_starts_as_the_bc_policy_and_learns_a_bounded_correction(demos):
    """``residual_scale`` + ``bootstrap="td3"``: residual RL on the BC policy. Before any update its action is
    the BC policy's own sample; updates (with the TD3+BC term) change the correction, which stays in bounds."""
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, residual_scale=0.2, bootstrap="td3", actor_bc_alpha=2.5,
                         lr=1e-3, **ONLINE)  # fmt: skip
    policy = ft.make_policy(explore=False)
    assert policy.mode == "rl" and ft.loss.residual
    ft.load_demos()
    emb = ft.demo_buffer[:8]["viola", "embedding"]
    policy.il_sample = True
    torch.manual_seed(3)
    acted, chose_bc = policy.act(emb)
    torch.manual_seed(3)
    torch.testing.assert_close(acted, ft.bc_proposal(ft.demo_buffer[:8].select("viola"))["bc_action"])
    assert not chose_bc.any()
    out_w = ft.actor.module.out.weight.detach().clone()
    metrics = [ft.update() for _ in range(5)]
    assert "actor_bc_mse" in metrics[-1] and not torch.equal(out_w, ft.actor.module.out.weight)
    base = torch.rand(8, 4) * 2 - 1
    with torch.no_grad():
        corrected = ft.actor.module(emb, base)
    assert (corrected - base).abs().max() <= 0.2 + 1e-6
    with pytest.raises(ValueError, match="residual_scale"):
        OnlineFinetuner(tiny_bc(), dataset=demos, residual_scale=3.0, **ONLINE)


def test_episode_transitions_store_the_discounted_return_that_followed_each_step():
    from viola_rl.agents.online import episode_transitions

    enc = find_module(tiny_bc().policy, ObjectCentricEncoder)
    tokens = torch.randn(4, 5, 16)  # (L + 1, N_tok, D); stored as token windows, not encoded
    kw = dict(encoder=enc, history=3, n_step=2, gamma=0.9, store="tokens")
    td = episode_transitions(
        tokens, torch.zeros(3, 4), torch.tensor([0.0, 0.0, 1.0]), True, mc_return=True, **kw
    )
    torch.testing.assert_close(td["mc_return"].reshape(-1), torch.tensor([0.81, 0.9, 1.0]))
    assert (
        "mc_return" not in episode_transitions(tokens, torch.zeros(3, 4), torch.zeros(3), False, **kw).keys()
    )


def test_cql_finetuner_stores_returns_with_the_demos_and_reports_the_penalty(demos):
    ft = OnlineFinetuner(tiny_bc(), dataset=demos, cql_alpha=0.5, residual_scale=0.1, **ONLINE)
    ft.load_demos()
    returns = ft.demo_buffer[: len(ft.demo_buffer)]["mc_return"].reshape(-1)
    assert returns.max() == 1.0 and 0 < returns.min() < 1  # every demo ends in success: gamma ** steps to go
    metrics = ft.update()
    assert "cql_penalty" in metrics and metrics["cql_penalty"] != 0.0
    assert ft.loss.cql_autocast is None  # fp32 unless asked
    # "auto": the hardware's low precision for the term where it has bf16 kernels (None, fp32, elsewhere)
    auto = OnlineFinetuner(tiny_bc(), dataset=demos, cql_alpha=0.5, cql_precision="auto", **ONLINE)
    assert auto.loss.cql_autocast == autocast_dtype(auto.bc.device, "auto")
    with pytest.raises(ValueError, match="cql_precision"):
        OnlineFinetuner(tiny_bc(), dataset=demos, cql_precision="bf8", **ONLINE)


def test_emaq_finetuner_trains_no_actor_and_self_imitation_steps_the_bc_head(demos):
    """rl_proposal=False: no actor optimiser, updates leave the actor alone and move the critic; with
    self_imitation each update also takes the filtered-BC step on the (shared) GMM head. Acting draws
    il_samples proposals and takes one of them."""
    with pytest.raises(ValueError, match="rl_proposal"):
        OnlineFinetuner(tiny_bc(), dataset=demos, rl_proposal=False, actor_pretrain_steps=10, **ONLINE)
    bc = tiny_bc()
    ft = OnlineFinetuner(bc, dataset=demos, rl_proposal=False, il_samples=4, self_imitation=True, **ONLINE)
    assert set(ft.optimizers) == {"critic", "bc"} and ft.loss.il_samples == 4 and not ft.loss.rl_proposal
    assert {id(p) for g in ft.optimizers["bc"].param_groups for p in g["params"]} == {
        id(p) for p in bc.head.parameters()
    }
    ft.load_demos()
    actor0, critic0 = ft.loss.actor_network_params.clone(), ft.loss.qvalue_network_params.clone()
    head0 = [p.detach().clone() for p in bc.head.parameters()]
    metrics = [ft.update() for _ in range(3)][-1]
    assert "loss_bc" in metrics and metrics["bc_chosen_frac"] == 1.0
    moved = lambda a, b: sum(float(d) for d in (a - b).abs().sum().values(True, True))  # noqa: E731
    assert moved(ft.loss.actor_network_params, actor0) == 0.0
    assert moved(ft.loss.qvalue_network_params, critic0) > 0.0
    assert any(not torch.equal(p, q) for p, q in zip(bc.head.parameters(), head0))
    pol = ft.make_policy(explore=True)
    assert pol.il_samples == 4 and not pol.rl_proposal
    plain = OnlineFinetuner(tiny_bc(), dataset=demos, il_proposal="mode", il_samples=4, **ONLINE)
    assert plain.loss.il_samples == 1 and "bc" not in plain.optimizers  # the mode is a single proposal


def test_awr_finetuner_weights_every_episode_and_saves_its_value_critic(demos, tmp_path):
    """method='awr': the GMM head (shared with the BC agent) and a state-value critic train on demos and
    every online episode; it acts with the BC policy; the value critic survives save/load."""
    bc = tiny_bc()
    ft = OnlineFinetuner(bc, dataset=demos, method="awr", critic_pretrain_steps=3, **ONLINE)
    assert set(ft.optimizers) == {"bc", "value"} and type(ft.make_policy()).__name__ == "BCPolicy"
    from viola_rl.modules.gmm import GMMHead

    assert find_module(ft.awr_loss.actor_network, GMMHead) is bc.head
    ft.load_demos()
    value0 = ft.awr_loss.value_network_params.clone()
    assert ft.warm_start()["critic_steps"] == 3.0
    head0 = [p.detach().clone() for p in bc.head.parameters()]
    metrics = ft.update()
    assert {"loss_value", "loss_actor", "weight_ess"} <= set(metrics)
    moved = sum(float(d) for d in (ft.awr_loss.value_network_params - value0).abs().sum().values(True, True))
    assert moved > 0 and any(not torch.equal(p, q) for p, q in zip(bc.head.parameters(), head0))
    ft.save(tmp_path / "awr")
    again = OnlineFinetuner.load(tmp_path / "awr")
    torch.testing.assert_close(
        again.awr_loss.value_network_params.to_dict(), ft.awr_loss.value_network_params.to_dict()
    )
    with pytest.raises(ValueError, match="finetune_encoder"):
        OnlineFinetuner(tiny_bc(), dataset=demos, method="awr", finetune_encoder=True, **ONLINE)
