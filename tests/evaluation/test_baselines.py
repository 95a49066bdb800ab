"""Baselines through the same agent: each trains a few steps and acts; the paper's augmentation per method."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from viola_rl.data.augment import RandomErasing, RandomShift
from viola_rl.evaluation.results import model_record

from ._helpers import SIZE, K, make_agent, make_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "syn.hdf5")


def _obs(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "agentview_image": rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8),
        "robot0_joint_pos": rng.normal(size=(n, 7)),
        "robot0_gripper_qpos": rng.normal(size=(n, 2)),
        "proposals": np.tile(np.array([2.0, 2.0, 20.0, 20.0], np.float32), (n, K, 1)),
    }


@pytest.mark.parametrize("policy", ["bc", "bc_rnn", "patch", "viola"])
def test_baseline_trains_and_acts(dataset, tmp_path, policy):
    agent = make_agent(dataset, tmp_path, policy)
    before = {k: v.clone() for k, v in agent.policy.state_dict().items()}
    agent.learn(total_steps=2, progress_bar=False)
    assert len(agent.trainer.curve["loss"]) == 2 and np.isfinite(agent.trainer.curve["loss"]).all()
    changed = [k for k, v in agent.policy.state_dict().items() if not torch.equal(v, before[k])]
    assert changed, f"{policy}: no weight changed after training"
    state = None
    for t in range(3):  # two environments, batched, with a per-env history
        actions, state = agent.predict(_obs(2, t), state=state, episode_start=np.array([t == 0, t == 0]))
        assert actions.shape == (2, 4) and np.all(np.abs(actions) <= 1.0)
    # paper: random erasing for VIOLA and its variants only (it hurt BC-RNN); replicate-pad shift for all
    stages = [type(m) for m in agent.trainer.augment]
    assert RandomShift in stages
    assert (RandomErasing in stages) == (policy in ("viola", "patch"))
    assert model_record(agent)["ablation"]["random_erasing"] == (policy in ("viola", "patch"))


def test_random_erasing_switch_off_is_honoured_and_recorded(dataset, tmp_path):
    agent = make_agent(dataset, tmp_path, "viola", random_erasing=False)
    agent.learn(total_steps=1, progress_bar=False)
    assert RandomErasing not in [type(m) for m in agent.trainer.augment]
    rec = model_record(agent)
    assert rec["ablation"]["random_erasing"] is False and rec["method"] == "VIOLA -random_erasing"


def test_region_switches_change_the_tokens_the_agent_acts_on(dataset, tmp_path):
    """Ablation ladder at the agent level: without region features there are no region tokens and the
    proposals are not needed to act; with them, moving the proposals changes the action."""
    plain = make_agent(dataset, tmp_path, "viola", region_visual=False, region_position=False)
    assert plain.encoder.net.tokens_per_step == 5 and not plain.uses_proposals
    obs = _obs(1, 0)
    obs.pop("proposals")
    plain.proposal_module = None  # would fail if it were called
    actions, _ = plain.predict(obs, deterministic=True, episode_start=True)
    assert actions.shape == (1, 4)
    full = make_agent(dataset, tmp_path, "viola")
    assert full.encoder.net.tokens_per_step == 5 + K
    a1, _ = full.predict(_obs(1, 0), deterministic=True, episode_start=True)
    moved = _obs(1, 0)
    moved["proposals"] = moved["proposals"] + 6.0
    a2, _ = full.predict(moved, deterministic=True, episode_start=True)
    assert not np.allclose(a1, a2)
