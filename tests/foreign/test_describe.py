"""A file this project did not write: its keys are read from the caller or the file, and every bad input is
refused before training with a message that names the problem and the fix."""

from __future__ import annotations

import numpy as np
import pytest

from tests.foreign.helpers import FOREIGN_KEYS, write_foreign
from viola_rl.agents.dataset_info import read_dataset_info
from viola_rl.data.describe import describe
from viola_rl.data.hdf5 import DatasetError
from viola_rl.keys import ObsKeys


def test_foreign_keys_detected_and_described(tmp_path):
    path = write_foreign(tmp_path / "f.hdf5", size=20)
    d = describe(path, check_env=False)
    # detection: the frontview camera is the workspace one, the wrist-named one the wrist camera
    assert d.obs_keys.workspace == "frontview_image" and d.obs_keys.wrist == "robot0_wrist_image"
    keys = ObsKeys(**FOREIGN_KEYS)
    info = read_dataset_info(path, keys, check_env=False)
    assert (info["joint_dim"], info["gripper_dim"], info["action_dim"], info["image_size"]) == (7, 1, 7, 20)
    assert info["obs_keys"] == keys and info["env_args"]["env_name"] == "Lift" and info["task"] is None


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        (dict(drop=("eef_quat",)), ["missing ['eef_quat']", "--arm-keys"]),
        (dict(image_dtype=np.float32), ["frontview_image is float32", "images must be uint8"]),
        (dict(sizes={1: 24}), ["24x24 images, but demo_0 has 20x20", "resize every demo"]),
        (dict(env_name="Lifft"), ["robosuite has no environment 'Lifft'", "Lift", "fix env_args"]),
    ],
    ids=["missing_key", "wrong_dtype", "mixed_sizes", "unknown_env"],
)
def test_bad_input_refused_before_training(tmp_path, kwargs, expected):
    from viola_rl import VIOLA

    path = write_foreign(tmp_path / "bad.hdf5", **kwargs)
    with pytest.raises(DatasetError) as err:
        VIOLA(None, path, "quick", obs_keys=FOREIGN_KEYS, logger=None)  # refused in the constructor
    message = str(err.value)
    assert str(path) in message and "cannot be trained on" in message
    for part in expected:
        assert part in message


def test_low_dim_of_wrong_dtype_named(tmp_path):
    import h5py

    path = write_foreign(tmp_path / "int.hdf5")
    with h5py.File(path, "a") as f:
        del f["data/demo_1/obs/gripper_pos"]
        f["data/demo_1/obs/gripper_pos"] = np.zeros((9, 1), dtype=np.int64)
    d = describe(path, ObsKeys(**FOREIGN_KEYS), check_env=False)
    assert d.problems == [
        "data/demo_1/obs/gripper_pos: low-dimensional inputs must be float (T, D), got int64 (9, 1); "
        "store them as float32/float64 (T, D)"
    ]
