"""render_quality="fast": the low-poly mesh cache, unchanged physics, culling, the option in every env API."""

from __future__ import annotations

import multiprocessing as mp
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import viola_envs
from viola_envs import meshes
from viola_envs.experts import make_expert

# torch (through viola_rl) is imported before any GL context exists: importing it later, next to live EGL
# contexts, crashed in triton's CUDA probing
from viola_rl.envs import check_render_quality, make_env

PEDESTAL_LIKE = 3000  # faces of the synthetic source mesh


def _sphere_obj(path: Path, n_faces: int = PEDESTAL_LIKE) -> Path:
    """A UV sphere written as OBJ with about ``n_faces`` triangles (a stand-in for a dense visual mesh)."""
    stacks = int(np.sqrt(n_faces / 2))
    slices = n_faces // (2 * stacks)
    verts = [(0.0, 0.0, 1.0)]
    for i in range(1, stacks):
        th = np.pi * i / stacks
        verts += [
            (np.sin(th) * np.cos(p), np.sin(th) * np.sin(p), np.cos(th))
            for p in np.arange(slices) * 2 * np.pi / slices
        ]
    verts.append((0.0, 0.0, -1.0))
    faces, ring = [], lambda i, j: 1 + (i - 1) * slices + j % slices  # noqa: E731
    for j in range(slices):
        faces.append((0, ring(1, j), ring(1, j + 1)))
        faces.append((len(verts) - 1, ring(stacks - 1, j + 1), ring(stacks - 1, j)))
    for i in range(1, stacks - 1):
        for j in range(slices):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1)
            faces += [(a, c, b), (b, c, d)]
    lines = [f"v {x} {y} {z}" for x, y, z in verts] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _build_in_child(args: tuple[str, str, int]) -> str:
    source, cache, budget = args
    return str(meshes.low_poly_copy(source, budget, cache=Path(cache)))


# ---------------------------------------------------------------------------------------------- the cache
def test_copy_is_built_once_and_reused(tmp_path, monkeypatch):
    src = _sphere_obj(tmp_path / "dense.obj")
    calls = []
    real = meshes.decimate
    monkeypatch.setattr(meshes, "decimate", lambda *a, **k: calls.append(1) or real(*a, **k))
    first = meshes.low_poly_copy(src, 200, cache=tmp_path / "cache")
    mtime = first.stat().st_mtime_ns
    second = meshes.low_poly_copy(src, 200, cache=tmp_path / "cache")
    assert first == second and len(calls) == 1 and second.stat().st_mtime_ns == mtime
    v, f = meshes._load_mesh(first)
    assert 100 <= len(f) <= 200 < PEDESTAL_LIKE * 0.9
    # the copy keeps the shape: every vertex still lies near the unit sphere
    assert np.abs(np.linalg.norm(v, axis=1) - 1).max() < 0.05
    # another budget or another source's bytes is another entry
    assert meshes.low_poly_copy(src, 400, cache=tmp_path / "cache") != first
    src.write_text(src.read_text() + "v 0 0 0\n")
    assert meshes.low_poly_copy(src, 200, cache=tmp_path / "cache") != first


def test_small_meshes_are_kept(tmp_path):
    src = _sphere_obj(tmp_path / "small.obj", n_faces=100)
    assert meshes.low_poly_copy(src, 800, cache=tmp_path / "cache") is None
    assert list((tmp_path / "cache").glob("*.keep"))  # the answer is cached too


def test_concurrent_builders_publish_one_complete_file(tmp_path):
    src = _sphere_obj(tmp_path / "dense.obj")
    cache = tmp_path / "cache"
    with mp.get_context("spawn").Pool(4) as pool:
        paths = pool.map(_build_in_child, [(str(src), str(cache), 200)] * 8)
    assert len(set(paths)) == 1
    assert meshes._is_intact(Path(paths[0]))
    assert [p.name for p in cache.iterdir() if p.name.endswith(".tmp")] == []


def test_corrupt_copy_is_rebuilt(tmp_path, caplog):
    src = _sphere_obj(tmp_path / "dense.obj")
    path = meshes.low_poly_copy(src, 200, cache=tmp_path / "cache")
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])  # truncated, as by a crash of a non-atomic writer
    assert not meshes._is_intact(path)
    assert meshes.low_poly_copy(src, 200, cache=tmp_path / "cache") == path
    assert path.read_bytes() == good and "damaged" in caplog.text


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("VIOLA_RL_CACHE", str(tmp_path / "c"))
    assert meshes.cache_dir() == tmp_path / "c" / "meshes"
    monkeypatch.delenv("VIOLA_RL_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert meshes.cache_dir() == tmp_path / "x" / "viola_rl" / "meshes"


def test_unknown_quality_is_refused():
    with pytest.raises(ValueError, match="render_quality 'medium'.*fast, full"):
        viola_envs.make_task("sorting", render_quality="medium")


# ------------------------------------------------------------------------------------------ the scene
@pytest.fixture(scope="module")
def pair():
    envs = {q: viola_envs.make_task("sorting", image_size=64, render_quality=q) for q in ("full", "fast")}
    yield envs
    for e in envs.values():
        e.close()


def test_fast_swaps_only_visual_meshes(pair):
    full, fast = pair["full"].env, pair["fast"].env
    report = fast.low_poly
    assert full.low_poly is None and report.swapped, "fast quality swapped no mesh"
    faces = lambda e: int(e.sim.model.mesh_facenum.sum())  # noqa: E731
    assert faces(fast) < 0.5 * faces(full)
    m_full, m_fast = full.sim.model, fast.sim.model
    for name in report.swapped:
        mid = m_fast.mesh_name2id(name)
        # about the budget; a mesh of many small pieces (the pedestal) keeps MIN_PIECE_FACES per piece
        before, after = m_full.mesh_facenum[mid], m_fast.mesh_facenum[mid]
        assert before > meshes.DEFAULT_FACE_BUDGET and after <= max(
            1.1 * meshes.DEFAULT_FACE_BUDGET, before / 4
        )
    # every geom that collides keeps its mesh
    collide = (m_full.geom_contype != 0) | (m_full.geom_conaffinity != 0)
    mesh_ids = m_full.geom_dataid[collide & (m_full.geom_type == 7)]
    assert np.array_equal(m_full.mesh_facenum[mesh_ids], m_fast.mesh_facenum[mesh_ids])


def test_physics_is_unchanged(pair):
    """Same masses, inertias, collision geoms, and bit-identical states under an expert's actions."""
    m_full, m_fast = pair["full"].env.sim.model, pair["fast"].env.sim.model
    for attr in ("body_mass", "body_inertia", "body_ipos", "body_iquat", "dof_damping", "jnt_range"):
        np.testing.assert_array_equal(getattr(m_full, attr), getattr(m_fast, attr), err_msg=attr)
    collide = (m_full.geom_contype != 0) | (m_full.geom_conaffinity != 0)
    for attr in ("geom_size", "geom_pos", "geom_quat", "geom_friction", "geom_rbound"):
        np.testing.assert_array_equal(
            getattr(m_full, attr)[collide], getattr(m_fast, attr)[collide], err_msg=attr
        )
    traces = {}
    for q, env in pair.items():
        env.set_camera_obs(False)
        obs = env.reset(seed=3)
        expert = make_expert(env, noise=0.05, seed=3)
        states = []
        for _ in range(60):
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            states.append(env.get_state())
            if term or trunc:
                break
        traces[q] = np.stack(states)
        env.set_camera_obs(True)
    np.testing.assert_array_equal(traces["full"], traces["fast"])


def test_frustum_culling_changes_no_pixel(pair):
    env = pair["fast"]
    env.reset(seed=0)
    base = env.env
    culled = base._outside_view(base.sim.model.camera_name2id("agentview"))
    assert 0 < culled.sum() < len(culled), "nothing (or everything) was outside agentview"
    with_cull = env.render_obs()
    base.render_quality = "full"  # same meshes, no culling
    try:
        without = env.render_obs()
    finally:
        base.render_quality = "fast"
    for key in with_cull:
        np.testing.assert_array_equal(with_cull[key], without[key], err_msg=key)


def test_fast_frames_look_like_full_frames(pair):
    for env in pair.values():
        env.reset(seed=5)
    full, fast = pair["full"].render_obs(), pair["fast"].render_obs()
    for key in full:
        diff = np.abs(full[key].astype(int) - fast[key].astype(int)).mean()
        assert 0 < diff < 6, (key, diff)


def test_option_reaches_every_api(tmp_path):
    task = viola_envs.make_task("sorting", image_size=32, camera_obs=False, render_quality="full")
    args = task.env_args()
    assert args["env_kwargs"]["render_quality"] == "full"
    rebuilt = viola_envs.make_task(**args["env_kwargs"])
    assert rebuilt.env.render_quality == "full"
    rebuilt.close()
    task.close()
    genv = gym.make("viola_envs/Sorting-v0", image_size=32, camera_obs=False, render_quality="full")
    assert genv.unwrapped._task.render_quality == "full"
    genv.close()
    tenv = make_env("sorting", image_size=32, camera_obs=False, render_quality="full")
    assert tenv.task_env.render_quality == "full" and tenv.task_env.env.low_poly is None
    tenv.close()
    default = viola_envs.make_task("sorting", image_size=32, camera_obs=False)
    assert default.render_quality == "fast" and default.env.low_poly.swapped
    default.close()


def test_mismatched_quality_is_refused(caplog):
    check_render_quality("fast", "fast")
    check_render_quality(None, "full")  # unknown: nothing to compare
    with pytest.raises(ValueError, match="render_quality='full' frames but the env renders 'fast'"):
        check_render_quality("full", "fast")
    check_render_quality("full", "fast", allow=True)
    assert "allow_render_mismatch" in caplog.text


def test_cache_is_reused_across_processes(tmp_path):
    """A second env build in a fresh process finds every copy and decimates nothing."""
    import subprocess
    import sys

    code = (
        "import viola_envs, viola_envs.meshes as m\n"
        "calls = []\n"
        "real = m.decimate\n"
        "m.decimate = lambda *a, **k: calls.append(1) or real(*a, **k)\n"
        "e = viola_envs.make_task('sorting', image_size=32, camera_obs=False)\n"
        "print('DECIMATED', len(calls), len(e.env.low_poly.swapped))\n"
    )
    env = {**os.environ, "VIOLA_RL_CACHE": str(tmp_path)}
    outs = [
        subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        ).stdout
        for _ in range(2)
    ]
    first, second = (
        line.split()[1:] for o in outs for line in o.splitlines() if line.startswith("DECIMATED")
    )
    assert int(first[0]) == int(first[1]) > 0 and int(second[0]) == 0 and second[1] == first[1]
