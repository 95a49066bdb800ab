"""Held-out loss and step snapshots: the two things a training-length / learning-rate choice reads."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from viola_rl.agents.imitation import ImitationAgent
from viola_rl.data.synthetic import write_synthetic

SIZE, K = 32, 4
TARGET = np.array([0.5, -0.3, 0.2, 1.0], np.float32)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Two training demos act TARGET; the held-out one (``mask/valid``) acts -TARGET.

    Fitting the training demos can then only make the held-out loss worse: a held-out loss measured on
    training windows would fall instead."""
    path = tmp_path_factory.mktemp("data") / "heldout.hdf5"
    write_synthetic(path, [14, 16, 15], image_size=SIZE, num_proposals=K, action_dim=4, seed=0)
    rng = np.random.default_rng(0)
    with h5py.File(path, "a") as f:
        for name, target in (("demo_0", TARGET), ("demo_1", TARGET), ("demo_2", -TARGET)):
            act = f["data"][name]["actions"]
            act[...] = np.clip(target + rng.normal(0, 0.02, act.shape), -1, 1).astype(np.float32)
        del f["mask/train"], f["mask/valid"]
        f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_1"]))
        f.create_dataset("mask/valid", data=np.array([b"demo_2"]))
    return path


def make_agent(dataset: Path, tmp: Path, **kw) -> ImitationAgent:
    torch.set_num_threads(1)
    kw.setdefault("total_steps", 12)
    return ImitationAgent(None, dataset, "quick", log_dir=tmp, exp_name="run", logger="csv", **kw)


def test_heldout_loss_is_measured_on_the_valid_demos_only(dataset, tmp_path):
    agent = make_agent(dataset, tmp_path, checkpoint_every=4, lr=3e-3)
    assert agent.info["valid_names"] == ["demo_2"]
    agent.learn(progress_bar=False)
    curve = agent.trainer.curve
    assert curve["heldout_step"] == [4.0, 8.0, 12.0]
    train, heldout = curve["ckpt_loss"], curve["heldout_loss"]
    assert train[-1] < train[0] - 1.0  # the training demos are learnt ...
    assert heldout[-1] > heldout[0] + 1.0  # ... and the held-out demo, acting the opposite, gets worse
    assert (tmp_path / "run/scalars/val/heldout_loss.csv").exists()


def test_snapshots_hold_the_weights_of_their_step_and_load_into_a_model(dataset, tmp_path):
    agent = make_agent(dataset, tmp_path / "a", snapshot_every=4, checkpoint_every=6, lr=3e-3)
    agent.learn(progress_bar=False)
    ckpts = tmp_path / "a/run/checkpoints"
    assert sorted(p.name for p in ckpts.glob("step_*.pt")) == [
        "step_000004.pt",
        "step_000008.pt",
        "step_000012.pt",
    ]
    # held-out loss at every snapshot step and every selection step (6, 12), once each
    assert agent.trainer.curve["heldout_step"] == [4.0, 6.0, 8.0, 12.0]

    # the same run stopped at step 8 had exactly the weights of the step-8 snapshot
    at_8: dict[str, torch.Tensor] = {}

    def stop_at_8(trainer, metrics) -> bool:
        if trainer.step == 8:
            at_8.update({k: v.detach().clone() for k, v in trainer.policy.state_dict().items()})
        return trainer.step < 8

    stopped = make_agent(dataset, tmp_path / "b", snapshot_every=4, checkpoint_every=6, lr=3e-3)
    stopped.learn(callback=stop_at_8, progress_bar=False)
    model = tmp_path / "model.pt"
    agent.save(model)
    loaded = ImitationAgent.load(model)
    info = loaded.load_weights(ckpts / "step_000008.pt")
    assert info["step"] == 8
    assert info["loss"] == pytest.approx(agent.trainer.curve["heldout_loss"][2])
    assert at_8
    for k, v in at_8.items():
        assert torch.equal(v.cpu(), loaded.policy.state_dict()[k]), k


def test_resume_keeps_the_heldout_curve_and_the_snapshots(dataset, tmp_path):
    full = make_agent(dataset, tmp_path / "full", snapshot_every=4, checkpoint_every=4, lr=3e-3)
    full.learn(progress_bar=False)
    part = make_agent(dataset, tmp_path / "part", snapshot_every=4, checkpoint_every=4, lr=3e-3)
    part.learn(callback=lambda trainer, metrics: trainer.step < 4, progress_bar=False)
    resumed = make_agent(dataset, tmp_path / "part", snapshot_every=4, checkpoint_every=4, lr=3e-3)
    resumed.learn(progress_bar=False, resume=True)
    assert resumed.trainer.curve["heldout_step"] == full.trainer.curve["heldout_step"]
    np.testing.assert_allclose(resumed.trainer.curve["heldout_loss"], full.trainer.curve["heldout_loss"])


def test_load_weights_refuses_another_architecture(dataset, tmp_path):
    agent = make_agent(dataset, tmp_path, snapshot_every=12)
    agent.learn(progress_bar=False)
    other = ImitationAgent(None, dataset, "quick", logger=None, num_layers=2)
    with pytest.raises(ValueError, match="num_layers"):
        other.load_weights(tmp_path / "run/checkpoints/step_000012.pt")
    with pytest.raises(ValueError, match="no policy weights"):
        torch.save({"format": "x"}, tmp_path / "junk.pt")
        other.load_weights(tmp_path / "junk.pt")


@pytest.mark.parametrize(("kw", "window"), [({}, 3), ({"rnn_horizon": 2}, 2)])
def test_bc_rnn_trains_on_windows_as_long_as_the_chunks_it_acts_in(dataset, kw, window):
    agent = ImitationAgent(None, dataset, "quick", logger=None, policy="bc_rnn", **kw)
    assert agent.policy_config.rnn_horizon == window
    assert agent.window_length == window
    batch = agent._training_data().sample()
    assert batch.shape[-1] == window


def test_a_training_seed_reproduces_and_another_seed_changes_init_data_order_and_result(dataset, tmp_path):
    def run(seed: int, name: str):
        agent = make_agent(dataset, tmp_path / name, seed=seed, total_steps=3, checkpoint_every=3)
        init = {k: v.clone() for k, v in agent.policy.state_dict().items()}
        torch.manual_seed(1234)  # whatever the caller's RNG state, the run's own seed decides
        agent = make_agent(dataset, tmp_path / name, seed=seed, total_steps=3, checkpoint_every=3)
        assert all(torch.equal(v, agent.policy.state_dict()[k]) for k, v in init.items())
        first = agent._training_data().sample()["robot0_joint_pos"][:, -1, 0]  # demo * 1000 + step
        agent = make_agent(dataset, tmp_path / name, seed=seed, total_steps=3, checkpoint_every=3)
        agent.learn(progress_bar=False)
        return init, first, agent.policy.state_dict()

    init_a, first_a, end_a = run(1, "a")
    init_b, first_b, end_b = run(1, "b")
    init_c, first_c, end_c = run(2, "c")
    assert torch.equal(first_a, first_b) and not torch.equal(first_a, first_c)
    for k in end_a:
        assert torch.equal(end_a[k], end_b[k]), k
    assert any(not torch.equal(init_a[k], init_c[k]) for k in init_a)
    assert any(not torch.equal(end_a[k], end_c[k]) for k in end_a)
