"""A foreign file's keys and image size become the policy's inputs, the same way for training and acting."""

from __future__ import annotations

import numpy as np
import torch

from tests.foreign.helpers import FOREIGN_KEYS, write_foreign
from viola_rl.data.inputs import load_policy_inputs, policy_inputs, resize_images
from viola_rl.keys import AGENTVIEW, EYE_IN_HAND, GRIPPER_QPOS, JOINT_POS, ObsKeys


def test_obs_keys_round_trip_and_default():
    keys = ObsKeys(**FOREIGN_KEYS)
    assert ObsKeys.from_dict(keys.to_dict()) == keys and not keys.is_default()
    assert ObsKeys.from_dict(None).is_default()
    assert keys.file_keys() == ("frontview_image", "robot0_wrist_image", "eef_pos", "eef_quat", "gripper_pos")


def test_policy_inputs_resize_concatenate_and_scale_boxes():
    keys = ObsKeys(**FOREIGN_KEYS)
    img = np.zeros((40, 40, 3), np.uint8)
    img[:, 20:] = 200  # right half bright
    obs = {"frontview_image": img, "robot0_wrist_image": img, "eef_pos": np.arange(3.0), "eef_quat": np.ones(4),
           "gripper_pos": np.array([0.5]), "proposals": np.array([[4.0, 8.0, 20.0, 40.0]], np.float32)}  # fmt: skip
    out = policy_inputs(obs, keys, 20)
    assert out[AGENTVIEW].shape == (3, 20, 20) and out[AGENTVIEW].dtype == torch.uint8
    assert out[EYE_IN_HAND].shape == (3, 20, 20)
    assert out[AGENTVIEW][0, 0, 0] == 0 and out[AGENTVIEW][0, 0, -1] == 200  # left dark, right bright
    torch.testing.assert_close(out[JOINT_POS], torch.tensor([0.0, 1, 2, 1, 1, 1, 1]))
    torch.testing.assert_close(out[GRIPPER_QPOS], torch.tensor([0.5]))
    torch.testing.assert_close(
        out["proposals"], torch.tensor([[2.0, 4.0, 10.0, 20.0]])
    )  # halved with the image


def test_resize_keeps_same_size_untouched():
    x = torch.randint(0, 256, (2, 3, 16, 16), dtype=torch.uint8)
    assert resize_images(x, 16) is x


def test_training_windows_from_a_foreign_file(tmp_path):
    path = write_foreign(tmp_path / "f.hdf5", lengths=(5, 4), size=24, proposals=3)
    td = load_policy_inputs(path, ["demo_0", "demo_1"], ObsKeys(**FOREIGN_KEYS), 16, proposals=True)
    assert td.shape == (9,)
    assert td[AGENTVIEW].shape == (9, 3, 16, 16) and td[JOINT_POS].shape == (9, 7)
    assert td["episode"].tolist() == [0] * 5 + [1] * 4 and td["action"].shape == (9, 7)
    assert float(td["proposals"].max()) <= 16.0 + 1e-4  # boxes scaled from 24 px to 16 px
