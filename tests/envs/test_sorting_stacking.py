"""Sorting and Stacking: placement ranges, variants, Sorting's success check (Stacking's: test_stacking.py)."""

from __future__ import annotations

import numpy as np
import pytest

import viola_envs
from tests.envs.scene_edit import teleport
from viola_envs.base import TABLE_OFFSET
from viola_envs.objects import BOX_A_HALF, BOX_B_HALF


def table_xy(pos: np.ndarray) -> np.ndarray:
    return pos[:2] - np.array(TABLE_OFFSET[:2])


def yaw_of(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def in_regions(xy: np.ndarray, regions) -> bool:
    return any(r[0] <= xy[0] <= r[1] and r[2] <= xy[1] <= r[3] for r in regions)


@pytest.fixture(scope="module")
def sorting():
    e = viola_envs.make_task("sorting", "placement", camera_obs=False)
    yield e
    e.close()


@pytest.fixture(scope="module")
def stacking():
    e = viola_envs.make_task("stacking", "distractor", camera_obs=False)
    yield e
    e.close()


def test_sorting_placement_variant_ranges(sorting):
    a_regions = [(0.20, 0.22, -0.02, 0.00), (0.20, 0.22, 0.05, 0.07)]
    b_regions = [(0.20, 0.22, 0.08, 0.10), (0.20, 0.22, 0.15, 0.17)]
    seen_a = set()
    for seed in range(6):
        sorting.reset(seed=seed)
        poses = sorting.object_poses()
        assert in_regions(table_xy(poses["cream_cheese"][0]), a_regions)
        assert in_regions(table_xy(poses["butter"][0]), b_regions)
        assert in_regions(table_xy(poses["bin"][0]), [(0.18, 0.20, -0.20, -0.18)])
        assert in_regions(table_xy(poses["bottle"][0]), [(0.0, 0.05, -0.1, 0.1), (0.25, 0.30, -0.1, 0.1)])
        assert abs(yaw_of(poses["cream_cheese"][1])) <= np.pi / 6 + 1e-9
        assert "distractor_box" not in poses
        seen_a.add(table_xy(poses["cream_cheese"][0])[1] > 0.02)
    assert seen_a == {True, False}  # both regions get used


def test_sorting_success_check(sorting):
    sorting.reset(seed=0)
    assert not sorting.is_success()
    bin_pos = sorting.object_poses()["bin"][0]
    floor = bin_pos[2] - 0.05 + 0.01
    teleport(sorting, "cream_cheese", bin_pos + [0, -0.03, floor - bin_pos[2] + BOX_A_HALF[2]])
    assert not sorting.is_success()  # only one box inside
    teleport(sorting, "butter", bin_pos + [0, 0.03, floor - bin_pos[2] + BOX_B_HALF[2]])
    assert sorting.is_success()
    _, reward, terminated, truncated, info = sorting.step(np.array([0, 0, 0, -1.0]))
    assert reward == 1.0 and terminated and not truncated and info["success"]
    sorting.reset(seed=0)
    teleport(sorting, "butter", bin_pos + [0.09, 0.0, 0.0])  # beside the bin
    assert not sorting.is_success()


def test_sorting_distractor_and_bottle():
    env = viola_envs.make_task("sorting", "distractor", camera_obs=False)
    try:
        env.reset(seed=2)
        poses = env.object_poses()
        assert in_regions(
            table_xy(poses["distractor_box"][0]), [(0.0, 0.05, 0.10, 0.20), (0.25, 0.30, 0.10, 0.20)]
        )
        # the bottle lies on its side: its axis (local z) is horizontal
        w, x, y, z = poses["bottle"][1]
        axis_z = 1 - 2 * (x * x + y * y)
        assert abs(axis_z) < 1e-6
        assert env.horizon == 1200
    finally:
        env.close()


def test_stacking_ranges_and_variant(stacking):
    for seed in range(4):
        stacking.reset(seed=seed)
        poses = stacking.object_poses()
        for top in ("top_cream_cheese", "top_butter"):
            assert in_regions(table_xy(poses[top][0]), [(0.05, 0.10, -0.10, 0.10)])
            assert abs(yaw_of(poses[top][1])) <= np.pi / 10 + 1e-9
        assert in_regions(table_xy(poses["base_butter"][0]), [(0.22, 0.28, 0.05, 0.10)])
        assert in_regions(table_xy(poses["base_cream_cheese"][0]), [(0.22, 0.28, -0.10, -0.05)])
        assert abs(yaw_of(poses["base_butter"][1])) <= np.pi / 20 + 1e-9
        assert in_regions(table_xy(poses["distractor_box"][0]), [(0.0, 0.05, -0.2, 0.2)])
        assert "target_region" not in poses  # visual marker, not an object
    assert stacking.horizon == 1000


def test_stacking_placement_variant():
    env = viola_envs.make_task("stacking", "placement", camera_obs=False)
    try:
        for seed in range(3):
            env.reset(seed=seed)
            poses = env.object_poses()
            ys = [table_xy(poses[t][0])[1] for t in ("top_cream_cheese", "top_butter")]
            assert all(0.10 <= abs(y) <= 0.12 for y in ys)
    finally:
        env.close()
