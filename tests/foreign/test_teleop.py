"""Teleoperation through robosuite's own Keyboard device, driven by synthetic key events through the device's
own callbacks (pynput's dummy backend: no display here), into robomimic-layout files; playback to MP4."""

from __future__ import annotations

import enum
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from tests.foreign.helpers import write_foreign


class _Key(enum.Enum):
    """Distinct special keys: the dummy backend's ``Key`` members are all one value (aliases of each other)."""

    up, down, left, right, space = range(5)


@pytest.fixture
def keyboard_cls(monkeypatch):
    # pynput needs an X display unless told to use its dummy backend (its listener thread then exits at once:
    # the events come from the test, through the device's own on_press / on_release)
    monkeypatch.setenv("PYNPUT_BACKEND", "dummy")
    import robosuite.devices.keyboard as keyboard

    monkeypatch.setattr(keyboard, "Key", _Key)  # the platform's key constants, not the device's logic
    return keyboard.Keyboard


def _keys():
    from pynput.keyboard import KeyCode

    return _Key, KeyCode


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_key_events_become_osc_actions(keyboard_cls):
    from viola_rl.teleop import DeviceActor, make_device

    env = SimpleNamespace(robots=[SimpleNamespace(arms=["right"])])  # what robosuite's Device reads of an env
    device = make_device("keyboard", env, pos_sensitivity=0.1)
    assert isinstance(device, keyboard_cls)
    Key, KeyCode = _keys()
    actor = DeviceActor(device, 7)
    actor.start()
    device.on_press(Key.down)  # +x
    device.on_press(KeyCode.from_char(";"))  # +z
    a = actor.act()
    assert a.shape == (7,) and a.dtype == np.float32
    np.testing.assert_allclose(a[:3], [0.375, 0.0, 0.375])  # 0.005 m per press x robosuite's keyboard gain 75
    assert a[6] == -1.0  # gripper open
    device.on_release(Key.space)  # toggles the gripper closed
    device.on_press(Key.left)  # -y
    a = actor.act()
    np.testing.assert_allclose(a[:3], [0.0, -0.375, 0.0])
    assert a[6] == 1.0
    assert not actor.reset_requested
    device.on_release(KeyCode.from_char("q"))  # robosuite's keyboard reset: the episode is discarded
    actor.act()
    assert actor.reset_requested
    pos4 = DeviceActor(device, 4)
    pos4.start()
    device.on_press(Key.up)
    np.testing.assert_allclose(pos4.act(), [-0.375, 0.0, 0.0, -1.0])


def test_spacemouse_absent_is_a_clear_error():
    from viola_rl.teleop import make_device

    with pytest.raises(ValueError, match="SpaceMouse .*(hid|pynput).*--device keyboard"):
        make_device("spacemouse", SimpleNamespace(robots=[]))


def _demo(t: int, value: float) -> dict:
    return {
        "obs": {"frontview_image": np.full((t, 8, 8, 3), 9, np.uint8), "eef_pos": np.full((t, 3), value)},
        "actions": np.full((t, 7), value, np.float32),
        "states": np.zeros((t, 32)),
        "attrs": {"source": "human:keyboard"},
    }


def test_appending_human_demos_to_a_scripted_file_is_resumable(tmp_path):
    from viola_rl.data.hdf5 import write_shard
    from viola_rl.teleop import append_shards

    path = write_foreign(tmp_path / "scripted.hdf5", lengths=(5, 6))
    parts = tmp_path / "parts"
    parts.mkdir()
    shards = [write_shard(parts, f"human_{i}", _demo(3 + i, float(i))) for i in range(2)]
    assert append_shards(path, shards[:1], {"env_name": "Lift"}) == 1
    assert append_shards(path, shards, {"env_name": "Lift"}) == 1  # the first is in the file already
    with h5py.File(path) as f:
        data = f["data"]
        assert sorted(data) == ["demo_0", "demo_1", "demo_2", "demo_3"]
        assert [data[f"demo_{i}"].attrs.get("source") for i in (2, 3)] == ["human:keyboard"] * 2
        assert "source" not in data["demo_0"].attrs  # the scripted demos are as they were
        np.testing.assert_array_equal(data["demo_3/actions"][()], np.full((4, 7), 1.0, np.float32))
        assert data.attrs["total"] == 5 + 6 + 3 + 4
        assert [n.decode() for n in f["mask/train"][()]] == ["demo_0", "demo_1", "demo_2", "demo_3"]
    assert not (tmp_path / "scripted.hdf5.tmp").exists()


def test_playback_writes_every_frame(tmp_path):
    import cv2

    from viola_rl.teleop import playback

    path = write_foreign(tmp_path / "f.hdf5", lengths=(7,), size=16)
    out = playback(path, "demo_0", tmp_path / "demo_0.mp4")
    cap = cv2.VideoCapture(str(out))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n += 1
        assert frame.shape == (16, 32, 3)  # the two cameras side by side
    assert n == 7
    with pytest.raises(ValueError, match="no data/demo_9"):
        playback(path, "demo_9", tmp_path / "x.mp4")
