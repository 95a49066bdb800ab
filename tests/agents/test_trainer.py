"""Trainer machinery: exact resume, RNG state round trip, atomic checkpoints, presets, schedules."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from viola_rl.agents.imitation import ImitationAgent
from viola_rl.agents.presets import PRESETS, TrainConfig, get_preset
from viola_rl.agents.rng import get_rng_state, seeded, set_rng_state
from viola_rl.agents.trainer import Trainer
from viola_rl.atomic import atomic_torch_save

from .test_viola import make_dataset


def test_rng_state_round_trip_through_weights_only(tmp_path):
    gen = torch.Generator().manual_seed(3)
    torch.rand(1), np.random.rand(), random.random(), torch.rand(1, generator=gen)
    atomic_torch_save(get_rng_state([gen]), tmp_path / "rng.pt")
    expected = (
        torch.rand(3),
        np.random.rand(3),
        [random.random() for _ in range(3)],
        torch.rand(2, generator=gen),
    )
    set_rng_state(torch.load(tmp_path / "rng.pt", weights_only=True), [gen])
    got = (
        torch.rand(3),
        np.random.rand(3),
        [random.random() for _ in range(3)],
        torch.rand(2, generator=gen),
    )
    assert torch.equal(expected[0], got[0]) and np.array_equal(expected[1], got[1])
    assert expected[2] == got[2] and torch.equal(expected[3], got[3])
    assert not list(tmp_path.glob(".*tmp*"))  # the temporary file was renamed away


def test_seeded_restores_the_outer_streams():
    torch.manual_seed(0)
    ref = torch.rand(2)
    torch.manual_seed(0)
    with seeded(5):
        a = torch.rand(4)
    with seeded(5):
        b = torch.rand(4)
    assert torch.equal(a, b) and torch.equal(torch.rand(2), ref)


def test_resume_equals_uninterrupted(tmp_path):
    torch.set_num_threads(1)
    data = make_dataset(tmp_path / "syn.hdf5")
    kw = dict(total_steps=4, checkpoint_every=2, history=2, logger=None)
    full = ImitationAgent(None, data, "quick", log_dir=tmp_path, exp_name="full", **kw)
    full.learn(progress_bar=False)
    # same run, interrupted after step 2 (last.pt was written at the step-2 checkpoint) ...
    part = ImitationAgent(None, data, "quick", log_dir=tmp_path, exp_name="part", **kw)
    part.learn(progress_bar=False, callback=lambda trainer, m: trainer.step < 2)
    assert part.trainer.step == 2
    # ... then a fresh process-like start resumes it
    resumed = ImitationAgent(None, data, "quick", log_dir=tmp_path, exp_name="part", **kw)
    resumed.learn(progress_bar=False, resume=True)
    assert resumed.trainer.step == 4
    assert resumed.trainer.curve["loss"] == full.trainer.curve["loss"]
    for (k, a), b in zip(
        full.trainer.policy.state_dict().items(), resumed.trainer.policy.state_dict().values()
    ):
        assert torch.equal(a, b), k
    last_full = torch.load(tmp_path / "full/checkpoints/last.pt", weights_only=True)
    last_res = torch.load(tmp_path / "part/checkpoints/last.pt", weights_only=True)
    assert last_full["scheduler"]["last_epoch"] == last_res["scheduler"]["last_epoch"] == 4
    assert last_full["config"] == last_res["config"]


class _MSELoss(torch.nn.Module):
    """A loss module of the trainer's kind for a linear net: ``loss_mse`` of ``net(x)`` against ``y``."""

    def __init__(self, net: torch.nn.Module, scale: float = 1.0):
        super().__init__()
        self.net, self.scale = net, scale

    def forward(self, td):
        from tensordict import TensorDict

        return TensorDict({"loss_mse": ((self.net(td["x"]) - td["y"]) ** 2).mean() * self.scale}, [])


def test_trainer_schedule_and_clip():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 1)

    def sample():
        from tensordict import TensorDict

        x = torch.randn(4, 3)
        return TensorDict({"x": x, "y": x.sum(-1, keepdim=True)}, [4])

    cfg = TrainConfig(total_steps=10, lr=1e-2, lr_min=1e-4, grad_clip=0.5, checkpoint_every=5)
    trainer = Trainer(net, _MSELoss(net, scale=1e3), sample, cfg, steps_per_epoch=5, channels_last=False)
    lrs = []
    trainer.fit(progress_bar=False, callback=lambda t, m: lrs.append(m["train/lr"]) or None)
    assert lrs[0] == pytest.approx(1e-2) and lrs[-1] < lrs[0] and min(lrs) >= 1e-4
    assert trainer.curve["ckpt_step"] == [5.0, 10.0]
    restarts = Trainer(
        net, _MSELoss(net, scale=1e3), sample, cfg.replace(lr_schedule="cosine_restarts"), steps_per_epoch=5
    )
    lrs.clear()
    restarts.fit(progress_bar=False, callback=lambda t, m: lrs.append(m["train/lr"]) or None)
    assert lrs[5] == pytest.approx(1e-2)  # restarted after one epoch


def test_presets():
    assert set(PRESETS) == {"paper", "cpu", "quick"}
    paper = get_preset("paper")
    network = [paper.policy_setting(k) for k in ("image_size", "num_proposals", "history")]
    assert (*network, paper.batch_size) == (128, 20, 10, 16)
    assert (paper.lr, paper.weight_decay, paper.grad_clip, paper.seed) == (1e-4, 1e-4, 10.0, 7)
    assert get_preset("paper", task="kitchen").grad_clip == 0.1
    assert get_preset("paper", task="kitchen", grad_clip=1.0).grad_clip == 1.0
    assert TrainConfig.from_dict(paper.to_dict()) == paper
    with pytest.raises(TypeError, match="lerning_rate"):
        get_preset("cpu", lerning_rate=1)
    with pytest.raises(ValueError, match="lr_schedule"):
        get_preset("cpu", lr_schedule="linear")
    with pytest.raises(ValueError, match="unknown preset"):
        get_preset("gpu")


@pytest.mark.gpu
@pytest.mark.parametrize("precision", ["auto", "fp16"])
def test_cuda_amp_training(tmp_path, precision):
    """bf16 autocast (auto) and fp16 + grad scaler on CUDA: finite, decreasing loss; resume state round trip."""
    if not torch.cuda.is_available():
        pytest.fail("the gpu marker needs a CUDA device")
    data = make_dataset(tmp_path / "syn.hdf5")
    agent = ImitationAgent(None, data, "quick", log_dir=tmp_path, exp_name="gpu", logger=None, device="cuda",
                  precision=precision, total_steps=12, checkpoint_every=6, lr=3e-3)  # fmt: skip
    agent.learn(progress_bar=False)
    losses = agent.trainer.curve["loss"]
    assert all(np.isfinite(losses)) and np.mean(losses[-3:]) < np.mean(losses[:3])
    assert agent.trainer.scaler.is_enabled() == (precision == "fp16")
    state = torch.load(tmp_path / "gpu/checkpoints/last.pt", weights_only=True)
    assert "cuda" in state["rng"]


def _tiny_trainer(steps: int = 2) -> Trainer:
    from tensordict import TensorDict

    net = torch.nn.Linear(3, 1)
    cfg = TrainConfig(total_steps=steps, lr=1e-2, checkpoint_every=steps, device="cpu")

    def sample():
        x = torch.randn(4, 3)
        return TensorDict({"x": x, "y": x.sum(-1, keepdim=True)}, [4])

    return Trainer(net, _MSELoss(net), sample, cfg, steps_per_epoch=steps, channels_last=False)


def test_training_on_a_busy_cpu_with_several_threads_warns(monkeypatch, caplog):
    """Several torch threads beside other jobs make each step wait for a parked thread: fit() says so, and says
    nothing with one thread, on an idle CPU, or under a load this process's own previous stage explains."""
    import viola_rl.hardware as hw

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        monkeypatch.setattr(hw, "load_average", lambda: [6.4, 6.0, 5.0])
        monkeypatch.setattr(hw.os, "cpu_count", lambda: 2)
        with caplog.at_level("WARNING", logger="viola_rl.agents.trainer"):
            _tiny_trainer().fit(progress_bar=False)
        assert any("--threads 1" in r.getMessage() and "6.4" in r.getMessage() for r in caplog.records)

        caplog.clear()
        torch.set_num_threads(1)
        with caplog.at_level("WARNING", logger="viola_rl.agents.trainer"):
            _tiny_trainer().fit(progress_bar=False)
        assert not caplog.records

        torch.set_num_threads(2)
        for load in (1.2, 3.0):  # idle; 2 collection workers and the main process just before
            monkeypatch.setattr(hw, "load_average", lambda load=load: [load, 1.0, 1.0])
            with caplog.at_level("WARNING", logger="viola_rl.agents.trainer"):
                _tiny_trainer().fit(progress_bar=False)
            assert not caplog.records
    finally:
        torch.set_num_threads(threads)
