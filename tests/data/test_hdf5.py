from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from viola_rl.data.hdf5 import DatasetError, load_demos
from viola_rl.data.synthetic import write_synthetic
from viola_rl.data.validation import info, info_main, validate
from viola_rl.data.writer import DemoWriter

LENGTHS = [5, 8, 3, 6, 4, 7, 5, 9, 6, 4, 5]


@pytest.fixture()
def dataset(tmp_path: Path) -> Path:
    return write_synthetic(tmp_path / "d.hdf5", LENGTHS, image_size=16, num_proposals=3)


def test_robomimic_layout_with_plain_h5py(dataset: Path) -> None:
    with h5py.File(dataset, "r") as f:
        data = f["data"]
        demos = sorted(data.keys(), key=lambda n: int(n.split("_")[1]))
        assert demos == [f"demo_{i}" for i in range(len(LENGTHS))]
        assert int(data.attrs["total"]) == sum(LENGTHS)
        env_args = json.loads(data.attrs["env_args"])
        assert {"env_name", "type", "env_kwargs"} <= set(env_args)
        for i, name in enumerate(demos):
            g = data[name]
            t = LENGTHS[i]
            assert int(g.attrs["num_samples"]) == t
            assert isinstance(g.attrs["model_file"], str)
            assert g["actions"].shape == (t, 4) and g["actions"].dtype == np.float32
            assert g["rewards"].shape == (t,) and g["dones"].shape == (t,)
            assert g["states"].shape[0] == t and g["states"].dtype == np.float64
            img = g["obs/agentview_image"]
            assert img.shape == (t, 16, 16, 3) and img.dtype == np.uint8
            assert g["obs/robot0_eye_in_hand_image"].dtype == np.uint8
            assert g["obs/robot0_joint_pos"].shape == (t, 7)
            assert g["obs/robot0_joint_pos"].dtype.kind == "f"
            assert g["obs/proposals"].shape == (t, 3, 4) and g["obs/proposals"].dtype == np.float32
        train = [n.decode() for n in f["mask/train"][()]]
        valid = [n.decode() for n in f["mask/valid"][()]]
        assert valid == ["demo_9"]
        assert sorted(train + valid) == sorted(demos)
        assert f["mask/train"].dtype.kind == "S"


def test_reader_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    writer = DemoWriter(tmp_path / "r.hdf5", env_args={"env_name": "x", "type": 1, "env_kwargs": {}})
    demos = []
    for t in (4, 6):
        d = {
            "obs": {
                "agentview_image": rng.integers(0, 256, (t, 8, 8, 3), dtype=np.uint8),
                "robot0_joint_pos": rng.normal(size=(t, 7)),
            },
            "actions": rng.uniform(-1, 1, (t, 4)).astype(np.float32),
            "rewards": np.r_[np.zeros(t - 1), 1.0],
            "dones": np.r_[np.zeros(t - 1), 1],
            "states": rng.normal(size=(t, 5)),
            "model_file": "<mujoco/>",
        }
        writer.add(d)
        demos.append(d)
    writer.finalize()
    td = load_demos(tmp_path / "r.hdf5", ["agentview_image", "robot0_joint_pos"])
    assert td.shape == (10,)
    assert td["agentview_image"].shape == (10, 3, 8, 8) and td["agentview_image"].dtype == torch.uint8
    np.testing.assert_array_equal(
        td["agentview_image"][:4].permute(0, 2, 3, 1).numpy(), demos[0]["obs"]["agentview_image"]
    )
    np.testing.assert_allclose(td["action"][4:].numpy(), demos[1]["actions"])
    np.testing.assert_allclose(
        td["robot0_joint_pos"][:4].numpy(), demos[0]["obs"]["robot0_joint_pos"], rtol=1e-6
    )
    assert td["robot0_joint_pos"].dtype == torch.float32
    assert td["episode"].tolist() == [0] * 4 + [1] * 6
    assert td["step"].tolist() == list(range(4)) + list(range(6))
    assert td["done"][:, 0].tolist() == [False] * 3 + [True] + [False] * 5 + [True]
    valid = load_demos(tmp_path / "r.hdf5", ["robot0_joint_pos"], split=["demo_1"])
    assert valid.shape == (6,) and "agentview_image" not in valid.keys()


def test_proposals_key(dataset: Path) -> None:
    td = load_demos(dataset, ["agentview_image", "proposals"])
    assert td["proposals"].shape == (sum(LENGTHS), 3, 4)


def test_missing_key_names_demo_and_key(dataset: Path) -> None:
    with pytest.raises(DatasetError, match=r"demo_0/obs has no key 'robot0_eef_pos'"):
        load_demos(dataset, ["robot0_eef_pos"])
    problems = validate(dataset, ["robot0_eef_pos"], strict=False)
    assert any("demo_3/obs: missing key 'robot0_eef_pos'" in p for p in problems)


def test_length_mismatch_names_demo_and_key(dataset: Path) -> None:
    with h5py.File(dataset, "r+") as f:
        del f["data/demo_2/obs/robot0_gripper_qpos"]
        f["data/demo_2/obs/robot0_gripper_qpos"] = np.zeros((2, 2))
    with pytest.raises(DatasetError, match=r"demo_2/obs/robot0_gripper_qpos has 2 steps"):
        load_demos(dataset, ["robot0_gripper_qpos"])
    with pytest.raises(DatasetError, match=r"demo_2/obs/robot0_gripper_qpos: 2 steps"):
        validate(dataset)


def test_nan_action_names_demo(dataset: Path) -> None:
    with h5py.File(dataset, "r+") as f:
        f["data/demo_4/actions"][2, 1] = np.nan
    with pytest.raises(DatasetError, match=r"demo_4/actions has a NaN/inf action at step 2"):
        load_demos(dataset, ["robot0_joint_pos"])
    assert "NaN" in info(dataset) and "problems: 1" in info(dataset)


def test_writer_rejects_bad_demo(tmp_path: Path) -> None:
    writer = DemoWriter(tmp_path / "b.hdf5")
    with pytest.raises(DatasetError, match="non-finite action at step 1"):
        writer.add({"obs": {}, "actions": np.array([[0.0], [np.nan]])})
    with pytest.raises(DatasetError, match="obs/x has 3 steps but actions has 2"):
        writer.add({"obs": {"x": np.zeros((3, 1))}, "actions": np.zeros((2, 1))})
    assert len(writer) == 0


def test_truncated_file_error_names_file(dataset: Path, tmp_path: Path) -> None:
    bad = tmp_path / "truncated.hdf5"
    bad.write_bytes(dataset.read_bytes()[: dataset.stat().st_size // 3])
    with pytest.raises(DatasetError, match="truncated.hdf5"):
        load_demos(bad)
    assert info_main(["--dataset", str(bad)]) == 1


def test_leftover_temp_files_are_cleaned(tmp_path: Path) -> None:
    path = tmp_path / "c.hdf5"
    parts = Path(f"{path}.parts")
    parts.mkdir()
    (parts / "demo_000001.tmp").write_bytes(b"half a file")
    Path(f"{path}.tmp").write_bytes(b"half a main file")
    writer = DemoWriter(path)
    assert not list(parts.glob("*.tmp")) and not Path(f"{path}.tmp").exists()
    assert len(writer) == 0


def test_color_aug_per_demo(tmp_path: Path) -> None:
    plain = write_synthetic(tmp_path / "p.hdf5", [4] * 10, image_size=16, seed=3)
    aug = write_synthetic(tmp_path / "a.hdf5", [4] * 10, image_size=16, seed=3, color_aug=True)
    with h5py.File(plain) as fp, h5py.File(aug) as fa:
        for i in range(10):
            for cam in ("agentview_image", "robot0_eye_in_hand_image"):
                same = np.array_equal(fp[f"data/demo_{i}/obs/{cam}"][()], fa[f"data/demo_{i}/obs/{cam}"][()])
                assert same == (i == 9), (i, cam)
        np.testing.assert_array_equal(fp["data/demo_0/actions"][()], fa["data/demo_0/actions"][()])
    again = write_synthetic(tmp_path / "a2.hdf5", [4] * 10, image_size=16, seed=3, color_aug=True)
    with h5py.File(aug) as fa, h5py.File(again) as fb:
        np.testing.assert_array_equal(
            fa["data/demo_0/obs/agentview_image"][()], fb["data/demo_0/obs/agentview_image"][()]
        )


def test_info_summary(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = info(dataset)
    assert f"demos: {len(LENGTHS)}" in text and f"samples: {sum(LENGTHS)}" in text
    assert "obs/agentview_image" in text and "uint8" in text and "(16, 16, 3)" in text
    assert "action min" in text and text.rstrip().endswith("problems: 0")
    assert info_main(["--dataset", str(dataset)]) == 0
    assert "demos: 11" in capsys.readouterr().out


def test_env_args_in_the_file_rebuild_an_equivalent_env(tmp_path: Path) -> None:
    """robomimic users rebuild the env from `data.attrs["env_args"]`: the rebuilt env must replay the stored
    states to the stored frames."""
    import viola_envs

    env = viola_envs.make_task("sorting", image_size=24)
    obs = [env.reset(seed=5)]
    states = [env.get_state()]
    for _ in range(3):
        obs.append(env.step(np.array([0.3, 0.0, 0.0, -1.0]))[0])
        states.append(env.get_state())
    writer = DemoWriter(tmp_path / "e.hdf5", env_args=env.env_args())
    writer.add({
        "obs": {k: np.stack([o[k] for o in obs]) for k in ("agentview_image", "robot0_joint_pos")},
        "actions": np.zeros((4, 4), np.float32), "rewards": np.zeros(4), "dones": np.zeros(4, np.int64),
        "states": np.stack(states), "model_file": env.model_xml(),
    })  # fmt: skip
    writer.finalize()
    env.close()
    with h5py.File(tmp_path / "e.hdf5", "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        stored_states = f["data/demo_0/states"][()]
        stored_frames = f["data/demo_0/obs/agentview_image"][()]
    rebuilt = viola_envs.make_task(**env_args["env_kwargs"])
    for state, frame in zip(stored_states, stored_frames):
        np.testing.assert_array_equal(rebuilt.reset_to(state)["agentview_image"], frame)
    rebuilt.close()
