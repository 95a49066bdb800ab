"""Open-loop replay of demos through predict: errors, gripper accuracy, history restarts per demo."""

from __future__ import annotations

from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from viola_rl.evaluation.open_loop import _finger_rule_accuracy, open_loop_errors

from ._helpers import SIZE, K, make_agent, make_dataset


class _EchoPolicy:
    """Acts as a function of the current frame's joints, so its exact answer is known; records restarts."""

    uses_proposals = True
    policy_config = SimpleNamespace(num_proposals=K, image_size=SIZE)

    def __init__(self, flip_gripper: bool = False) -> None:
        self.flip, self.starts, self.calls = flip_gripper, [], 0

    def predict(self, observation, state=None, episode_start=None, deterministic=False):  # noqa: ANN001
        assert observation["proposals"].shape == (1, K, 4) and deterministic
        self.calls += 1
        self.starts.append(bool(episode_start[0]))
        j = observation["robot0_joint_pos"][0]
        grip = -np.sign(j[3]) if self.flip else np.sign(j[3])
        return np.array([[j[1] / 10, j[2] / 10, 0.0, grip]], np.float32), state


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = make_dataset(tmp_path_factory.mktemp("ol") / "syn.hdf5")
    with h5py.File(path, "a") as f:  # actions the echo policy reproduces exactly
        for name in f["data"]:
            j = f["data"][name]["obs/robot0_joint_pos"][()]
            f["data"][name]["actions"][...] = np.stack(
                [j[:, 1] / 10, j[:, 2] / 10, np.zeros(len(j)), np.sign(j[:, 3])], -1
            )
    return path


def test_a_policy_that_reproduces_the_demos_scores_zero_error(dataset):
    policy = _EchoPolicy()
    res = open_loop_errors(policy, dataset, split=None)
    assert res["steps"] == 8 + 9 == policy.calls
    np.testing.assert_allclose(res["mse_per_dim"], 0.0, atol=1e-10)
    assert res["gripper_sign_accuracy"] == 1.0
    # the history restarts at the first step of each demo, and only there
    assert policy.starts == [True] + [False] * 7 + [True] + [False] * 8


def test_wrong_gripper_sign_is_counted(dataset):
    res = open_loop_errors(_EchoPolicy(flip_gripper=True), dataset, split=None)
    assert res["gripper_sign_accuracy"] == 0.0
    assert res["mse_per_dim"][-1] == pytest.approx(4.0)  # (+-1 - -+1)^2
    np.testing.assert_allclose(res["mse_per_dim"][:3], 0.0, atol=1e-10)


def test_finger_rule_accuracy_known_cases():
    opening = np.array([0.08, 0.08, 0.04, 0.04, 0.08])
    assert _finger_rule_accuracy(opening, np.array([-1, -1, 1, 1, -1])) == 1.0  # closed <=> narrow
    assert _finger_rule_accuracy(opening, np.array([-1, 1, 1, 1, -1])) == pytest.approx(0.8)


def test_unknown_split_is_a_clear_error(dataset):
    with pytest.raises(ValueError, match="no split mask/nope"):
        open_loop_errors(_EchoPolicy(), dataset, split="nope")


def test_real_agent_replays(dataset, tmp_path):
    res = open_loop_errors(make_agent(dataset, tmp_path), dataset, split=None, max_demos=1)
    assert res["steps"] == 8 and len(res["mse_per_dim"]) == 4
    assert 0.0 <= res["gripper_sign_accuracy"] <= 1.0
