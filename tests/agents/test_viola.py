"""The VIOLA agent: learning on a tiny synthetic dataset, predict's cached history, save/load, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from viola_rl.agents.imitation import ImitationAgent
from viola_rl.data.hdf5 import load_demos
from viola_rl.data.synthetic import write_synthetic

SIZE, K, T = 32, 4, 3
TARGET = np.array([0.5, -0.3, 0.2, 1.0], np.float32)


def make_dataset(path: Path) -> Path:
    """Random images, constant expert action: a policy can only lower its NLL by learning it."""
    write_synthetic(path, [14, 16], image_size=SIZE, num_proposals=K, action_dim=4, seed=0)
    with h5py.File(path, "a") as f:
        for name in f["data"]:
            act = f["data"][name]["actions"]
            noise = np.random.default_rng(0).normal(0, 0.02, act.shape).astype(np.float32)
            act[...] = np.clip(TARGET + noise, -1, 1)
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("data") / "syn.hdf5")


@pytest.fixture(scope="module")
def agent(dataset, tmp_path_factory) -> ImitationAgent:
    """An untrained agent (acting tests do not need trained weights)."""
    return make_agent(dataset, tmp_path_factory.mktemp("runs"))


def make_agent(dataset: Path, tmp: Path, **kw) -> ImitationAgent:
    torch.set_num_threads(1)
    kw.setdefault("total_steps", 4)
    return ImitationAgent(None, dataset, "quick", log_dir=tmp, exp_name="run", logger="csv", history=T, **kw)


def frame(demos: TensorDict, i: int) -> dict[str, torch.Tensor]:
    keys = [
        "agentview_image",
        "robot0_eye_in_hand_image",
        "robot0_joint_pos",
        "robot0_gripper_qpos",
        "proposals",
    ]
    return {k: demos[k][i] for k in keys}


def test_learn_lowers_the_loss(dataset, tmp_path):
    agent = make_agent(dataset, tmp_path, total_steps=12, checkpoint_every=4, lr=3e-3)
    agent.learn(progress_bar=False)
    losses = agent.trainer.curve["loss"]
    assert len(losses) == 12
    assert np.mean(losses[-3:]) < np.mean(losses[:3]) - 1.0
    # the checkpoint kept is the lowest selection loss, and it is what the policy now holds
    assert agent.trainer.best_loss == min(agent.trainer.curve["ckpt_loss"])
    best = torch.load(tmp_path / "run/checkpoints/best.pt", weights_only=True)
    for k, v in agent.policy.state_dict().items():
        assert torch.equal(v.cpu(), best["policy"][k])
    scalars = tmp_path / "run/scalars"
    assert (scalars / "train/loss_bc.csv").exists() and (scalars / "train/lr.csv").exists()
    assert (scalars / "charts/predictions_per_s.csv").exists()


def test_predict_cache_matches_batched_forward(dataset, agent):
    demos = load_demos(dataset)[:6]
    for start in (True, False):  # fresh internal state, then an explicit episode_start
        if start:
            agent.reset()
        actions = [
            agent.predict(frame(demos, i), episode_start=(i == 0), deterministic=True)[0] for i in range(6)
        ]
        for i in (1, 5):  # a partial window (left-padded, masked) and a full one after the cache rolled
            idx = [max(0, j) for j in range(i - T + 1, i + 1)]
            window = demos[idx].unsqueeze(0)
            window["mask"] = torch.tensor([[j >= 0 for j in range(i - T + 1, i + 1)]])
            expected = agent.action_distribution(window).deterministic_sample[0, -1].numpy()
            np.testing.assert_allclose(actions[i], expected, atol=1e-5)


def test_predict_batched_over_envs_and_layouts(dataset, agent):
    demos = load_demos(dataset)
    one = {k: v.numpy() for k, v in frame(demos, 0).items()}
    hwc = dict(one, agentview_image=one["agentview_image"].transpose(1, 2, 0))
    a_chw, _ = agent.predict(one, state=None, episode_start=True, deterministic=True)
    a_hwc, _ = agent.predict(hwc, episode_start=True, deterministic=True)
    np.testing.assert_allclose(a_chw, a_hwc, atol=1e-6)
    batch = TensorDict({k: torch.as_tensor(np.stack([v, v])) for k, v in one.items()}, batch_size=[2])
    actions, state = agent.predict(batch, deterministic=True)
    assert actions.shape == (2, 4) and state.n_envs == 2
    np.testing.assert_allclose(actions[0], a_chw, atol=1e-5)


def test_predict_acts_in_eval_mode_whatever_mode_the_policy_was_left_in(dataset, agent):
    obs = frame(load_demos(dataset), 2)
    agent.policy.eval()
    expected, _ = agent.predict(obs, state=None, episode_start=True, deterministic=True)
    for left_training in (agent.policy, agent.encoder):  # all of it, or one part (dropout, drop-path inside)
        left_training.train()
        actions, _ = agent.predict(obs, state=None, episode_start=True, deterministic=True)
        np.testing.assert_array_equal(actions, expected)
        assert not any(m.training for m in agent.policy.modules())


def test_save_load_same_actions(dataset, agent, tmp_path):
    obs = frame(load_demos(dataset), 3)
    path = agent.save(tmp_path / "model.pt")
    loaded = ImitationAgent.load(path)
    torch.manual_seed(123)
    a1 = [agent.predict(obs, episode_start=i == 0)[0] for i in range(3)]
    torch.manual_seed(123)
    a2 = [loaded.predict(obs, episode_start=i == 0)[0] for i in range(3)]
    np.testing.assert_array_equal(np.stack(a1), np.stack(a2))
    assert loaded.policy_config == agent.policy_config


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda o: o.pop("robot0_joint_pos"), "robot0_joint_pos"),
        (
            lambda o: o.update(agentview_image=np.zeros((3, 16, 16), np.uint8)),
            r"agentview_image.*\(3, 32, 32\)",
        ),
        (lambda o: o.update(robot0_eye_in_hand_image=np.zeros((3, 32, 32), np.float32)), "uint8"),
        (lambda o: o.update(proposals=np.zeros((K + 1, 4), np.float32)), r"proposals.*\(4, 4\)"),
        (lambda o: o.update(robot0_gripper_qpos=np.zeros(3)), r"robot0_gripper_qpos.*\(2,\)"),
    ],
)
def test_predict_bad_input(dataset, agent, change, match):
    obs = {k: v.numpy() for k, v in frame(load_demos(dataset), 0).items()}
    change(obs)
    with pytest.raises((KeyError, ValueError, TypeError), match=match):
        agent.predict(obs)


def test_unknown_hyperparameter_is_named(dataset, tmp_path):
    with pytest.raises(TypeError, match="learning_rate"):
        make_agent(dataset, tmp_path, learning_rate=1e-3)


def test_train_main_cli(dataset, tmp_path, capsys):
    from viola_rl.commands.train import main as train_main

    argv = ["--dataset", str(dataset), "--preset", "quick", "--total-steps", "2", "--log-dir", str(tmp_path)]
    argv += ["--exp-name", "cli", "--logger", "none", "--no-progress", "--set", "history=2", "lr=0.001"]
    argv += ["--set", "random_erasing=false"]  # benchmarks/task_table.py's ablation switches
    threads = torch.get_num_threads()
    try:
        assert train_main([*argv, "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1  # what the busy-CPU warning tells a user to pass
    finally:
        torch.set_num_threads(threads)
    loaded = ImitationAgent.load(tmp_path / "cli/model.pt")
    assert loaded.policy_config.history == 2 and not loaded.policy_config.random_erasing
    assert loaded.config.lr == 1e-3 and loaded.config.total_steps == 2
    assert "saved" in capsys.readouterr().out


@pytest.mark.parametrize("policy", ["viola", "bc"])
def test_proprio_norm_standardises_with_training_demo_stats_and_is_saved(dataset, tmp_path, policy):
    from viola_rl.modules import ProprioNorm

    agent = make_agent(dataset, tmp_path, policy=policy, proprio_norm=True)
    norms = [m for m in agent.policy.modules() if isinstance(m, ProprioNorm)]
    assert norms, "proprio_norm=True must put a ProprioNorm in the policy"
    demos = load_demos(dataset, split=agent.info["names"])
    joint, grip = demos["robot0_joint_pos"].double(), demos["robot0_gripper_qpos"].double()
    for norm in norms:
        torch.testing.assert_close(norm.joint_mean.double(), joint.mean(0), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(
            norm.gripper_std.double(), grip.std(0, unbiased=False), atol=1e-5, rtol=1e-5
        )
    zj, zg = norms[0](joint.float(), grip.float())
    for z in (zj, zg):  # what the linear projections see: zero mean, unit spread per dimension
        torch.testing.assert_close(z.mean(0), torch.zeros(z.shape[1]), atol=1e-3, rtol=0)
        torch.testing.assert_close(z.std(0, unbiased=False), torch.ones(z.shape[1]), atol=1e-3, rtol=0)
    loaded = ImitationAgent.load(agent.save(tmp_path / "model.pt"))
    for a, b in zip(norms, [m for m in loaded.policy.modules() if isinstance(m, ProprioNorm)], strict=True):
        torch.testing.assert_close(a.gripper_std, b.gripper_std)
        torch.testing.assert_close(a.joint_mean, b.joint_mean)


def test_proprio_norm_off_by_default_and_in_the_paper_preset(dataset, tmp_path):
    from viola_rl.agents.presets import get_preset
    from viola_rl.modules import ProprioNorm

    agent = make_agent(dataset, tmp_path)
    assert not any(isinstance(m, ProprioNorm) for m in agent.policy.modules())
    assert not get_preset("paper").model.get("proprio_norm", False)


def test_acting_proposes_with_the_weights_the_demos_were_proposed_with(tmp_path, caplog, monkeypatch):
    """A dataset proposed with other sim-RPN weights: the agent records that source, keeps it through save /
    load (and reads it from the dataset for checkpoints that predate the field), and acts with those weights."""
    from viola_rl.proposals.rpn import DEFAULT_WEIGHTS, SimRPN, find_sim_rpn_weights, weights_digest

    torch.manual_seed(5)
    other = tmp_path / "weights" / "older_rpn.pt"
    other.parent.mkdir()
    torch.save(SimRPN(width=8, channels=16).state_dict(), other)
    (other.with_suffix(".json")).write_text('{"model_config": {"width": 8, "channels": 16}}')
    data = tmp_path / "proposed.hdf5"
    make_dataset(data)
    source = f"sim_rpn:{weights_digest(other)}"
    with h5py.File(data, "a") as f:
        f["data"].attrs["proposal_source"] = source
    assert find_sim_rpn_weights(source, [other.parent]) == other
    assert find_sim_rpn_weights(f"sim_rpn:{weights_digest(DEFAULT_WEIGHTS)}") is not None  # shipped: found
    assert find_sim_rpn_weights("torchvision:fasterrcnn:0123") is None

    agent = make_agent(data, tmp_path)
    assert agent.proposal_source == source
    loaded = ImitationAgent.load(agent.save(tmp_path / "m.pt"))
    assert loaded.proposal_source == source
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    payload.pop("proposal_source")  # a checkpoint from before the field: the dataset still names the source
    torch.save(payload, tmp_path / "old.pt")
    assert ImitationAgent.load(tmp_path / "old.pt").proposal_source == source

    import viola_rl.proposals.rpn as rpn_mod

    real = rpn_mod.find_sim_rpn_weights
    monkeypatch.setattr(
        rpn_mod, "find_sim_rpn_weights", lambda s, search=(): real(s, [other.parent])
    )  # shipped
    module = loaded.get_proposal_module()
    rpn = module.proposal_model.model if hasattr(module.proposal_model, "model") else module.proposal_model
    assert rpn.config["width"] == 8  # the older weights, not the shipped default
    ref = torch.load(other, weights_only=True)
    assert all(torch.equal(v, ref[k]) for k, v in rpn.state_dict().items())
    from viola_rl.modules.compose import default_proposal_module

    composed = default_proposal_module(SIZE, K, tmp_path / "m.pt").proposal_model  # encoder composition too
    assert (composed.model if hasattr(composed, "model") else composed).config["width"] == 8

    unknown = make_agent(data, tmp_path)
    unknown.proposal_source = "sim_rpn:000000000000"
    with caplog.at_level("WARNING"):
        unknown.get_proposal_module()
    assert "none of the shipped RPN weights" in caplog.text


def _set_env_kwargs(path: Path, **env_kwargs) -> None:
    with h5py.File(path, "a") as f:
        f["data"].attrs["env_args"] = json.dumps({"env_name": "sorting", "type": 1, "env_kwargs": env_kwargs})


def test_render_quality_travels_from_dataset_to_checkpoint_to_evaluation(dataset, tmp_path):
    import viola_envs
    from viola_rl.evaluation.rollout import evaluate_policy

    path = tmp_path / "full.hdf5"
    path.write_bytes(dataset.read_bytes())
    _set_env_kwargs(path, task="sorting", render_quality="full")
    agent = make_agent(path, tmp_path)
    assert agent.render_quality == "full"
    loaded = ImitationAgent.load(agent.save(tmp_path / "m.pt"))
    assert loaded.render_quality == "full"
    env = viola_envs.make_task("sorting", image_size=SIZE, render_quality="fast")
    with pytest.raises(ValueError, match="render_quality='full' frames but the env renders 'fast'"):
        evaluate_policy(loaded, env, 1, horizon=2)
    result = evaluate_policy(loaded, env, 1, horizon=2, allow_render_mismatch=True)
    env.close()
    assert result.n_episodes == 1
    # a file of one of the tasks from before render qualities existed was rendered with full meshes
    _set_env_kwargs(path, task="sorting")
    assert make_agent(path, tmp_path).render_quality == "full"
    # another env's file: unknown, nothing to compare
    assert make_agent(dataset, tmp_path).render_quality is None
