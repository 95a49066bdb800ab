"""End to end on a dataset and env this project did not write the layout for: robosuite's own ``Lift``
(``robosuite.make``), recorded in robomimic's layout at 84 px with OSC_POSE; trained a few steps, evaluated in
``Lift``, read back by robomimic's own ``SequenceDataset``, and teleoperated with synthetic key events."""

from __future__ import annotations

import enum
import json

import h5py
import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def lift_file(tmp_path_factory):
    from viola_rl.data.episodes import collect_robosuite_demos
    from viola_rl.proposals.dataset import propose_dataset, sim_rpn_source
    from viola_rl.proposals.rpn import pretrained_proposals

    path = tmp_path_factory.mktemp("lift") / "lift.hdf5"
    collect_robosuite_demos(path, 2, image_size=84, seed=0)
    propose_dataset(path, pretrained_proposals(84, k=4), sim_rpn_source(), 4, progress=False)
    return path


def test_file_is_robosuite_lift_in_robomimic_layout(lift_file):
    with h5py.File(lift_file) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert env_args["env_name"] == "Lift" and env_args["type"] == 1
        arm = env_args["env_kwargs"]["controller_configs"]["body_parts"]["right"]
        assert arm["type"] == "OSC_POSE"
        demo = f["data/demo_0"]
        assert demo["actions"].shape[1] == 7 and demo["obs/agentview_image"].shape[1:] == (84, 84, 3)
        assert demo.attrs["source"] == "scripted:LiftExpert" and demo["rewards"][-1] == 1


def test_robomimic_sequence_dataset_reads_our_file(lift_file):
    pytest.importorskip("robomimic")
    import robomimic.utils.obs_utils as obs_utils
    from robomimic.utils.dataset import SequenceDataset
    from robomimic.utils.file_utils import get_env_metadata_from_dataset

    obs_utils.initialize_obs_utils_with_obs_specs(
        {"obs": {"low_dim": ["robot0_eef_pos", "robot0_gripper_qpos"], "rgb": ["agentview_image"]}}
    )
    keys = ("robot0_eef_pos", "robot0_gripper_qpos", "agentview_image")
    ds = SequenceDataset(
        hdf5_path=str(lift_file), obs_keys=keys, dataset_keys=("actions", "rewards", "dones"),
        seq_length=10, pad_seq_length=True, hdf5_cache_mode="low_dim", filter_by_attribute="train",
        load_next_obs=True,
    )  # fmt: skip
    with h5py.File(lift_file) as f:
        total = int(f["data"].attrs["total"])
    assert len(ds) == total
    item = ds[0]
    assert item["actions"].shape == (10, 7) and item["rewards"].shape == (10,)
    assert item["obs"]["agentview_image"].shape == (10, 84, 84, 3)  # robomimic converts HWC -> CHW later
    assert item["next_obs"]["robot0_eef_pos"].shape == (10, 3)
    assert get_env_metadata_from_dataset(str(lift_file))["env_name"] == "Lift"


def test_train_few_steps_then_evaluate_in_lift(lift_file, tmp_path):
    from viola_rl import VIOLA
    from viola_rl.evaluation.dataset_env import dataset_scenes, evaluate_in_dataset_env, seed_scenes

    model = VIOLA(None, lift_file, "quick", logger=None, log_dir=tmp_path, num_proposals=4)
    assert model.policy_config.action_dim == 7 and model.policy_config.image_size == 32  # 84 px resized
    model.learn(total_steps=2, progress_bar=False)
    model.save(tmp_path / "m.pt")
    agent = VIOLA.load(tmp_path / "m.pt")
    assert agent.env_args["env_name"] == "Lift" and agent.obs_keys.is_default()
    scenes = seed_scenes(agent.env_args, [0, 1])
    assert scenes[0].state.shape == (32,) and not np.allclose(scenes[0].state, scenes[1].state)
    results = tmp_path / "eval.jsonl"
    summary = evaluate_in_dataset_env(
        agent,
        agent.env_args,
        scenes,
        results_path=results,
        num_workers=1,
        horizon=3,
        model_path=tmp_path / "m.pt",
    )
    assert summary["task"] == "Lift" and summary["variants"]["seeds"]["episodes_per_run"] == {"0": 2}
    again = evaluate_in_dataset_env(  # resumable: nothing left to play
        agent,
        agent.env_args,
        scenes,
        results_path=results,
        num_workers=1,
        horizon=3,
        model_path=tmp_path / "m.pt",
    )
    assert again["timing"] == {} and len(dataset_scenes(lift_file)) == 2


def test_actions_of_another_size_than_the_env_refused(lift_file, tmp_path):
    from viola_rl.agents.dataset_info import read_dataset_info
    from viola_rl.data.hdf5 import DatasetError

    bad = tmp_path / "pos.hdf5"
    with h5py.File(lift_file) as src, h5py.File(bad, "w") as dst:
        for key in src:
            src.copy(src[key], dst, name=key)
        dst["data"].attrs.update(dict(src["data"].attrs))
        for name in ("demo_0", "demo_1"):
            acts = dst[f"data/{name}/actions"][()]
            del dst[f"data/{name}/actions"]
            dst[f"data/{name}/actions"] = acts[:, [0, 1, 2, 6]]  # OSC_POSITION-style 4-D
    with pytest.raises(
        DatasetError, match=r"actions are 4-D but robosuite's Lift .* takes 7-D; record the demos"
    ):
        read_dataset_info(bad)


class _Key(enum.Enum):
    up, down, left, right, space = range(5)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_keyboard_teleop_appends_a_human_lift_demo(lift_file, tmp_path, monkeypatch):
    """A 'human' that only presses keys (through robosuite's Keyboard callbacks) lifts the cube; the demo is
    appended to the scripted file and marked human:keyboard."""
    import shutil

    monkeypatch.setenv("PYNPUT_BACKEND", "dummy")
    import robosuite.devices.keyboard as keyboard
    from pynput.keyboard import KeyCode

    from viola_rl.teleop import DeviceActor, make_device, make_task_for, teleoperate

    monkeypatch.setattr(keyboard, "Key", _Key)  # distinct key constants (the dummy backend's are aliases)
    path = tmp_path / "mixed.hdf5"
    shutil.copyfile(lift_file, path)
    task = make_task_for("Lift", path)
    task.horizon = 120
    device = make_device("keyboard", task.env, pos_sensitivity=0.1)
    phase = {"name": "above", "grasped": 0}

    def typist(obs) -> None:  # noqa: ANN001
        cube, eef = obs["cube_pos"], obs["robot0_eef_pos"]
        target = cube + [0, 0, 0.06] if phase["name"] == "above" else cube + [0, 0, -0.005]
        if phase["name"] in ("grasp", "lift"):
            target = np.array([eef[0], eef[1], eef[2] + (0.1 if phase["name"] == "lift" else 0.0)])
        for axis, (neg, pos) in enumerate([(_Key.up, _Key.down), (_Key.left, _Key.right),
                                           (KeyCode.from_char("."), KeyCode.from_char(";"))]):  # fmt: skip
            err = target[axis] - eef[axis]
            if abs(err) > 0.008:
                device.on_press(pos if err > 0 else neg)
        if (
            phase["name"] == "above"
            and np.abs((target - eef)[:2]).max() < 0.01
            and abs(target[2] - eef[2]) < 0.02
        ):
            phase["name"] = "down"
        elif phase["name"] == "down" and abs(target[2] - eef[2]) < 0.01:
            phase["name"] = "grasp"
            device.on_release(_Key.space)  # close the gripper
        elif phase["name"] == "grasp":
            phase["grasped"] += 1
            if phase["grasped"] >= 8:
                phase["name"] = "lift"

    try:
        out = teleoperate(task, path, DeviceActor(device, 7), demos=1, max_episodes=1, max_fps=None, seed=5,
                          on_frame=typist)  # fmt: skip
    finally:
        task.close()
    assert out == {"episodes": 1, "kept": 1, "added": 1}
    with h5py.File(path) as f:
        assert sorted(f["data"]) == ["demo_0", "demo_1", "demo_2"]
        assert f["data/demo_2"].attrs["source"] == "human:keyboard"
        assert f["data/demo_0"].attrs["source"] == "scripted:LiftExpert"
        assert f["data/demo_2/rewards"][-1] == 1 and f["data/demo_2/actions"].shape[1] == 7
