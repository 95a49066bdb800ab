from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from viola_rl.data.collect import attempt_seed, collect_demos
from viola_rl.data.hdf5 import load_demos
from viola_rl.data.validation import validate

# A stand-in env/expert with TaskEnv's interface: fast, deterministic per seed, ~30 % failures.
FAKE = textwrap.dedent(
    """
    import os, time
    import numpy as np

    class FakeEnv:
        action_dim = 4
        def __init__(
            self, task, variant="canonical", image_size=32, controller="OSC_POSITION", camera_obs=True,
            render_quality="fast",
        ):  # fmt: skip
            self.size, self.camera_obs, self.task = image_size, camera_obs, task
            self.delay = float(os.environ.get("FAKE_DELAY", "0"))
        def _obs(self):
            obs = {"robot0_joint_pos": np.full(7, self.t, float), "robot0_gripper_qpos": np.full(2, self.tag, float)}
            if self.camera_obs:
                obs.update(self.render_obs())
            return obs
        def reset(self, seed=None):
            rng = np.random.default_rng(seed)
            self.tag, self.length, self.fails, self.t = float(seed % 997), 6 + seed % 5, rng.random() < 0.3, 0
            return self._obs()
        def step(self, action):
            time.sleep(self.delay)
            self.t += 1
            end = self.t >= self.length
            success = end and not self.fails
            return self._obs(), float(success), success, end and not success, {"success": success, "sim_failure": False}
        def get_state(self):
            return np.array([self.t, self.tag, self.length, self.fails], float)
        def reset_to(self, state):
            self.t, self.tag, self.length, self.fails = int(state[0]), state[1], int(state[2]), bool(state[3])
            return self._obs()
        def render_obs(self):
            v = int(self.t * 10 + self.tag) % 256
            return {k: np.full((self.size, self.size, 3), v, np.uint8) for k in ("agentview_image", "robot0_eye_in_hand_image")}
        def set_camera_obs(self, on):
            self.camera_obs = bool(on)
        def env_args(self):
            return {"env_name": self.task, "type": 1, "env_kwargs": {"task": self.task, "camera_obs": self.camera_obs}}
        def model_xml(self):
            return "<mujoco model='fake'/>"

    class FakeExpert:
        def __init__(self, env, noise=0.0, seed=None):
            self.rng = np.random.default_rng(seed)
        def reset(self):
            self.a = self.rng.uniform(-1, 1, 4)
        def act(self, obs):
            return self.a

    def make_env(task, **kw):
        return FakeEnv(task, **kw)

    def make_expert(env, noise=0.0, seed=None):
        return FakeExpert(env, noise, seed)
    """
)
FAKE_ARGS = {"env_factory": "fake_collect_env:make_env", "expert_factory": "fake_collect_env:make_expert"}


@pytest.fixture()
def fake_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    mod_dir = tmp_path / "mod"
    mod_dir.mkdir()
    (mod_dir / "fake_collect_env.py").write_text(FAKE)
    monkeypatch.syspath_prepend(str(mod_dir))  # spawned workers inherit sys.path
    return mod_dir


def _n_parts(path: Path) -> int:
    return len(list(Path(f"{path}.parts").glob("attempt_*.hdf5")))


def test_attempt_seed_is_deterministic() -> None:
    assert attempt_seed(0, 3) == attempt_seed(0, 3) != attempt_seed(0, 4) != attempt_seed(1, 3)


def test_collect_kill_and_resume(fake_module: Path, tmp_path: Path) -> None:
    n = 6
    killed = tmp_path / "killed.hdf5"
    env = dict(
        os.environ,
        PYTHONPATH=f"{fake_module}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        FAKE_DELAY="0.03",
    )
    cmd = [
        sys.executable,
        "-m",
        "viola_rl.data.collect",
        "--task",
        "sorting",
        "--demos",
        str(n),
        "--dataset",
        str(killed),
        "--image-size",
        "16",
    ]
    cmd += ["--env-factory", FAKE_ARGS["env_factory"], "--expert", FAKE_ARGS["expert_factory"]]
    proc = subprocess.Popen(
        cmd, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.time() + 60
    while _n_parts(killed) < 2 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, (
        f"collector ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    )
    os.killpg(proc.pid, signal.SIGKILL)  # the collector and its workers (its own process group)
    proc.wait()
    assert not killed.exists() and 2 <= _n_parts(killed) < n

    stats = collect_demos("sorting", n, killed, image_size=16, **FAKE_ARGS)
    assert stats.resumed_demos >= 2
    validate(killed)
    with h5py.File(killed) as f:
        assert len(f["data"]) == n and int(f["data"].attrs["total"]) > 0
    assert not Path(f"{killed}.parts").exists()

    # the same result as an uninterrupted run: demos do not depend on timing or the kill
    clean = tmp_path / "clean.hdf5"
    clean_stats = collect_demos("sorting", n, clean, image_size=16, workers=2, **FAKE_ARGS)
    assert clean_stats.failures > 0 and clean_stats.successes >= n
    a = load_demos(killed, ["robot0_gripper_qpos", "agentview_image"])
    b = load_demos(clean, ["robot0_gripper_qpos", "agentview_image"])
    assert a.shape == b.shape
    assert np.array_equal(a["action"].numpy(), b["action"].numpy())
    assert np.array_equal(a["agentview_image"].numpy(), b["agentview_image"].numpy())

    # a finished file is left alone; asking for a different count is an error
    assert collect_demos("sorting", n, clean, image_size=16, **FAKE_ARGS).attempts == 0
    with pytest.raises(ValueError, match="already exists with 6 demos"):
        collect_demos("sorting", n + 1, clean, image_size=16, **FAKE_ARGS)


def test_collect_layout_and_rendered_frames(fake_module: Path, tmp_path: Path) -> None:
    path = tmp_path / "d.hdf5"
    collect_demos("sorting", 3, path, image_size=16, workers=1, color_aug=False, drop_first=2, **FAKE_ARGS)
    with h5py.File(path) as f:
        g = f["data/demo_0"]
        t = int(g.attrs["num_samples"])
        states = g["states"][()]
        # drop_first steps are not stored; frame i was rendered from state i
        assert states[0, 0] == 2
        np.testing.assert_array_equal(g["obs/robot0_joint_pos"][:, 0], states[:, 0])
        expected = (states[:, 0] * 10 + states[:, 1]).astype(int) % 256
        np.testing.assert_array_equal(g["obs/agentview_image"][:, 0, 0, 0], expected)
        assert g["obs/agentview_image"].shape == (t, 16, 16, 3)
        assert g["dones"][-1] == 1 and g["rewards"][-1] == 1.0
        assert "camera_obs" in f["data"].attrs["env_args"]
        # every demo says who made it, as teleoperated and collect-robosuite demos do
        assert {f["data"][n].attrs["source"] for n in f["data"]} == {"scripted:FakeExpert"}


def test_settings_mismatch_on_resume(fake_module: Path, tmp_path: Path) -> None:
    path = tmp_path / "m.hdf5"
    parts = Path(f"{path}.parts")
    parts.mkdir()
    (parts / "collect.json").write_text('{"task": "sorting", "seed": 1}')
    with pytest.raises(ValueError, match="other settings"):
        collect_demos("sorting", 2, path, seed=0, **FAKE_ARGS)


@pytest.mark.slow
@pytest.mark.parametrize("render", ["after", "online"])
def test_collect_real_sorting_expert(tmp_path: Path, render: str) -> None:
    """Two real Sorting demos with the scripted expert at 32 px (about a minute on 2 CPU cores)."""
    path = tmp_path / f"sorting_{render}.hdf5"
    stats = collect_demos("sorting", 2, path, image_size=32, workers=2, render=render, seed=0)
    assert stats.successes >= 2
    validate(path, ["robot0_joint_pos", "robot0_gripper_qpos", "agentview_image", "robot0_eye_in_hand_image"])
    td = load_demos(path, ["agentview_image", "robot0_joint_pos"])
    assert td["agentview_image"].shape[1:] == (3, 32, 32)
    assert td["agentview_image"].float().std() > 5, "rendered frames are not blank"
    with h5py.File(path) as f:
        import json

        env_args = json.loads(f["data"].attrs["env_args"])
        assert env_args["env_kwargs"]["task"] == "sorting" and env_args["env_kwargs"]["camera_obs"] is True
        assert "<mujoco" in f["data/demo_0"].attrs["model_file"]
    print(f"render={render}: {stats}")
