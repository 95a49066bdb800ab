"""Fixed evaluation scenes: reproducible from seeds, shipped files intact, exact restores, clear errors."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from viola_envs import initial_states as ist
from viola_envs.core import make_task

SHIPPED = [(t, v) for t in ("sorting", "stacking") for v in ist.VARIANTS]


def test_episode_seed_is_stable_and_distinct():
    assert ist.episode_seed("sorting", "canonical", 0, 0) == ist.episode_seed("sorting", "canonical", 0, 0)
    seeds = {ist.episode_seed(t, v, r, e) for t in ("sorting", "stacking") for v in ("canonical", "placement")
             for r in range(3) for e in range(100)}  # fmt: skip
    assert len(seeds) == 2 * 2 * 3 * 100
    assert all(0 <= s < 2**31 for s in seeds)


@pytest.mark.parametrize(("task", "variant"), SHIPPED)
def test_shipped_files_load(task, variant):
    scenes = ist.load(task, variant, check_model=False)
    assert scenes.states.shape[:2] == (ist.N_RUNS, ist.N_EPISODES) and scenes.states.dtype == np.float64
    np.testing.assert_array_equal(scenes.episode_index[1], np.arange(ist.N_EPISODES))
    # different runs and episodes are different scenes
    assert not np.array_equal(scenes.states[0], scenes.states[1])
    assert len({s.tobytes() for s in scenes.states[0]}) == ist.N_EPISODES
    manifest = json.loads((ist.DATA_DIR / ist.MANIFEST).read_text())
    assert manifest["files"][f"{task}_{variant}.npz"]["state_dim"] == scenes.state_dim


def test_regenerating_a_run_reproduces_the_shipped_file():
    env = make_task("sorting", variant="placement", camera_obs=False)
    stored = ist.load("sorting", "placement", env=env).run(2)
    fresh = ist.generate("sorting", "placement", runs=[2], env=env)
    env.close()
    np.testing.assert_array_equal(fresh.seeds, stored.seeds)
    # bit-equal on the CPU that wrote the file; another CPU's libm (sin/cos of the sampled yaws) may differ
    # in the last bit, which is far below anything a scene depends on
    np.testing.assert_allclose(fresh.states, stored.states, rtol=0, atol=1e-12)


@pytest.mark.parametrize("variant", ["canonical", "camera_jitter"])
def test_restore_is_bit_identical_with_rendering(variant):
    scenes = ist.load("sorting", variant)
    env = make_task("sorting", variant=variant, image_size=48, camera_obs=True, gt_boxes=True)
    state, episode = scenes.states[0, 3], int(scenes.episode_index[0, 3])
    first = env.reset(initial_state=state, episode_index=episode)
    np.testing.assert_array_equal(env.get_state(), state)
    env.reset(seed=123, episode_index=episode + 1)
    second = env.reset(initial_state=state, episode_index=episode)
    np.testing.assert_array_equal(env.get_state(), state)
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)
    # the stored state is exactly the scene its seed samples
    fresh = env.reset(seed=int(scenes.seeds[0, 3]), episode_index=episode)
    np.testing.assert_array_equal(env.get_state(), state)
    np.testing.assert_array_equal(fresh["agentview_image"], first["agentview_image"])
    env.close()


def test_missing_and_mismatching_files_raise(tmp_path):
    with pytest.raises(FileNotFoundError, match="viola-rl initial-states generate --tasks sorting"):
        ist.load("sorting", "canonical", directory=tmp_path)
    real = ist.load("sorting", "canonical", check_model=False)
    wrong = ist.InitialStates("sorting", "canonical", real.states[..., :-2], real.episode_index, real.seeds)
    ist.save(wrong, tmp_path)
    n = real.state_dim
    with pytest.raises(
        ValueError, match=rf"state size {n - 2} .* has {n}.*generate --tasks sorting --variants canonical"
    ):
        ist.load("sorting", "canonical", directory=tmp_path)
    (tmp_path / "sorting_canonical.npz").write_bytes(b"corrupt")
    with pytest.raises(ValueError, match="sha256"):
        ist.load("sorting", "canonical", directory=tmp_path)
    with pytest.raises(ValueError, match="valid"):
        ist.load("sorting", "upside_down")


def test_cli_generate_verify_info(tmp_path, capsys):
    assert ist.main(["generate", "--tasks", "stacking", "--variants", "distractor", "--episodes", "3",
                     "--out", str(tmp_path)]) == 0  # fmt: skip
    scenes = ist.load("stacking", "distractor", directory=tmp_path, check_model=False)
    assert scenes.states.shape[:2] == (3, 3)
    shipped = ist.load("stacking", "distractor", check_model=False)
    np.testing.assert_array_equal(scenes.states, shipped.states[:, :3])
    assert ist.main(["info", "--out", str(tmp_path)]) == 0
    assert "stacking_distractor.npz" in capsys.readouterr().out


@pytest.mark.slow
def test_cli_verify_shipped_run():
    assert ist.main(["verify", "--tasks", "all", "--variants", "all", "--run", "1"]) == 0


@pytest.mark.skipif(
    importlib.util.find_spec("viola_envs.kitchen") is None, reason="kitchen task not written yet"
)
def test_kitchen_files_shipped():
    for variant in ist.VARIANTS:  # the model check builds an env: do it for one variant only
        scenes = ist.load("kitchen", variant, check_model=variant == "canonical")
        assert scenes.states.shape[:2] == (ist.N_RUNS, ist.N_EPISODES)
