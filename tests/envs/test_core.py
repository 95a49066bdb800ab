"""TaskEnv contract: names, actions, observations, state replay, cameras, gt boxes, failures."""

from __future__ import annotations

import numpy as np
import pytest

import viola_envs
from viola_envs.core import IMAGE_KEYS, PROPRIO_KEYS

SIZE = 64


@pytest.fixture(scope="module")
def env():
    e = viola_envs.make_task("sorting", image_size=SIZE, gt_boxes=True)
    yield e
    e.close()


def project(env, world: np.ndarray) -> tuple[float, float]:
    """Pixel (col, row) of a world point in the upright agentview image."""
    sim = env.env.sim
    cid = sim.model.camera_name2id("agentview")
    rel = sim.data.cam_xmat[cid].reshape(3, 3).T @ (world - sim.data.cam_xpos[cid])
    f = (SIZE / 2) / np.tan(np.deg2rad(sim.model.cam_fovy[cid]) / 2)
    return SIZE / 2 + f * rel[0] / -rel[2], SIZE / 2 - f * rel[1] / -rel[2]


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="valid tasks: sorting, stacking, kitchen"):
        viola_envs.make_task("sortin")
    with pytest.raises(ValueError, match="valid variants: canonical, placement, distractor, camera_jitter"):
        viola_envs.make_task("sorting", "canonicl")
    with pytest.raises(ValueError, match="OSC_POSITION"):
        viola_envs.make_task("sorting", controller="JOINT")
    assert viola_envs.TASKS == ("sorting", "stacking", "kitchen")


def test_action_validation(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"expected \(4,\)"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0]))
    assert env.step_count == 0  # rejected before MuJoCo


def test_reset_step_keys_shapes_dtypes(env):
    obs = env.reset(seed=0)
    spec = env.obs_spec()
    assert set(obs) == set(spec)
    assert set(IMAGE_KEYS) | set(PROPRIO_KEYS) | {"object", "gt_boxes", "gt_boxes_valid"} == set(obs)
    obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, 0.0, -1.0]))
    for key, (shape, dtype) in spec.items():
        assert obs[key].shape == shape and obs[key].dtype == dtype, key
    assert reward == 0.0 and not terminated and not truncated
    reached = info.pop("subgoals")
    assert info == {"success": False, "sim_failure": False, "step": 1}
    assert reached.dtype == bool and reached.shape == (len(env.subgoal_names),) and not reached.any()
    assert env.action_dim == 4 and env.horizon == 1000


def test_images_upright(env):
    obs = env.reset(seed=0)
    raw = env.env.sim.render(SIZE, SIZE, camera_name="agentview")  # OpenGL: bottom row first
    assert np.array_equal(obs["agentview_image"], raw[::-1])
    # the butter box is yellow: its projected centre must be yellow in the upright image
    col, row = project(env, env.object_poses()["butter"][0])
    r, g, b = obs["agentview_image"][int(row), int(col)].astype(int)
    assert r > 120 and g > 100 and b < 0.7 * g, (r, g, b)
    # the robot (far from the camera) is above the objects, which are above the image bottom
    names = env.env.box_instance_names
    boxes = obs["gt_boxes"]
    assert boxes[names.index("RethinkMount0"), 1] < boxes[names.index("cream_cheese"), 1]


def test_state_replay_bit_exact(env):
    env.reset(seed=3)
    for _ in range(4):
        env.step(np.array([0.5, -0.2, 0.1, 1.0]))
    state = env.get_state()
    obs = env._get_obs()
    env.reset(seed=11)
    again = env.reset_to(state)
    for key in obs:
        assert np.array_equal(obs[key], again[key]), key
    assert np.array_equal(env.get_state(), state)
    via_reset = env.reset(seed=5, initial_state=state)
    assert np.array_equal(via_reset["robot0_joint_pos"], obs["robot0_joint_pos"])
    with pytest.raises(ValueError, match="expected"):
        env.reset_to(state[:-1])


def test_seed_determines_scene(env):
    a = env.reset(seed=7)["object"]
    b = env.reset(seed=7)["object"]
    c = env.reset(seed=8)["object"]
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_gt_boxes_cover_objects(env):
    obs = env.reset(seed=1)
    boxes, valid = obs["gt_boxes"], obs["gt_boxes_valid"]
    names = env.env.box_instance_names
    assert boxes.shape == (16, 4) and valid.sum() == len(names)
    assert np.all(boxes[valid] >= 0) and np.all(boxes[valid] <= SIZE)
    assert np.all(boxes[valid, 2] > boxes[valid, 0]) and np.all(boxes[valid, 3] > boxes[valid, 1])
    assert not valid[len(names) :].any() and not boxes[~valid].any()
    for name in ("cream_cheese", "butter", "bottle"):
        x0, y0, x1, y1 = boxes[names.index(name)]
        col, row = project(env, env.object_poses()[name][0])
        assert x0 - 1 <= col <= x1 + 1 and y0 - 1 <= row <= y1 + 1, name
    assert "table" not in " ".join(names)


def test_camera_obs_toggle_and_render_obs(env):
    env.set_camera_obs(False)
    try:
        obs = env.reset(seed=0)
        assert "agentview_image" not in obs and "robot0_joint_pos" in obs
        imgs = env.render_obs()
        assert imgs["agentview_image"].shape == (SIZE, SIZE, 3)
    finally:
        env.set_camera_obs(True)
    assert np.array_equal(env.reset(seed=0)["agentview_image"], imgs["agentview_image"])


def test_sim_failure_truncates(env, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to ./MUJOCO_LOG.TXT
    env.reset(seed=0)
    env.env.sim.data.qvel[:] = np.nan
    obs, reward, terminated, truncated, info = env.step(np.zeros(4))
    assert truncated and not terminated and info["sim_failure"] and reward == 0.0
    assert all(np.all(np.isfinite(v)) for v in obs.values() if v.dtype.kind == "f")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4))
    env.reset(seed=0)
    env.env.sim.data.qacc_warmstart[:] = 1e30
    env.env.sim.data.qvel[:] = 1e12
    _, _, _, truncated, info = env.step(np.zeros(4))
    assert truncated and info["sim_failure"]


def test_camera_jitter_moves_only_agentview():
    env = viola_envs.make_task("sorting", "camera_jitter", image_size=SIZE, horizon=3)
    try:
        a = env.reset(seed=0, episode_index=0)
        b = env.reset(seed=0, episode_index=2)
        c = env.reset(seed=0, episode_index=5)  # 5 mod 5 == 0
        assert not np.array_equal(a["agentview_image"], b["agentview_image"])
        assert np.array_equal(a["robot0_eye_in_hand_image"], b["robot0_eye_in_hand_image"])
        assert np.array_equal(a["agentview_image"], c["agentview_image"])
        env.set_camera_pose_index(None)
        nominal = env.render_obs()["agentview_image"]
        assert not np.array_equal(nominal, a["agentview_image"])
        assert env.horizon == 3
        for _ in range(3):
            _, _, terminated, truncated, info = env.step(np.zeros(4))
        assert truncated and not terminated and info["step"] == 3 and not info["sim_failure"]
        args = env.env_args()
        assert args["env_kwargs"]["variant"] == "camera_jitter" and args["type"] == 1
    finally:
        env.close()


def test_osc_pose_and_env_args_rebuild():
    env = viola_envs.make_task("stacking", controller="OSC_POSE", camera_obs=False)
    try:
        assert env.action_dim == 7
        rebuilt = viola_envs.make_task(**env.env_args()["env_kwargs"])
        assert rebuilt.action_dim == 7 and rebuilt.task == "stacking" and not rebuilt.camera_obs
        s1, s2 = env.reset(seed=4), rebuilt.reset(seed=4)
        assert np.array_equal(s1["object"], s2["object"])
        assert env.model_xml() == rebuilt.model_xml() and "<mujoco" in env.model_xml()
        rebuilt.close()
        obs, *_ = env.step(np.array([0, 0, 0.5, 0, 0, 0, -1.0]))
        assert "agentview_image" not in obs
    finally:
        env.close()


def test_rendering_survives_a_second_env_in_the_same_process():
    """Building and closing another env (as a state-size check does) must not garble this env's frames:
    each render makes its own GL context current."""
    a = viola_envs.make_task("sorting", image_size=32)
    obs = a.reset(seed=3)
    state, reference = a.get_state(), obs["agentview_image"].copy()
    b = viola_envs.make_task("stacking", image_size=32)
    b.reset(seed=0)
    b.close()
    again = a.reset_to(state)
    np.testing.assert_array_equal(again["agentview_image"], reference)
    c = viola_envs.make_task("sorting", image_size=32)  # alive and rendering in between
    c.reset(seed=4)
    np.testing.assert_array_equal(a.reset_to(state)["agentview_image"], reference)
    a.close()
    c.close()


def test_a_stored_scene_plays_out_the_same_every_time():
    """reset(initial_state=...) restarts the controllers at the loaded pose: the same actions from the same
    stored scene give the same trajectory, whatever scene the env held before, and the trajectory of a reset
    that sampled that scene from its seed (to solver round-off)."""
    from viola_envs import initial_states

    scenes = initial_states.load("sorting", "canonical").run(0)
    env = viola_envs.make_task("sorting", camera_obs=False)
    actions = np.random.default_rng(0).uniform(-1, 1, (15, env.action_dim))

    def play(**reset_kwargs):
        env.reset(**reset_kwargs)
        for a in actions:
            env.step(a)
        return env.get_state()

    sampled = play(seed=int(scenes.seeds[0, 0]))
    first = play(initial_state=scenes.states[0, 0])
    play(seed=123)  # another scene in between
    second = play(initial_state=scenes.states[0, 0])
    env.close()
    np.testing.assert_array_equal(first, second)
    np.testing.assert_allclose(first, sampled, rtol=0, atol=1e-6)
