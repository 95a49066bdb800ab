"""Random robomimic-layout datasets, for tests and benchmarks of the data pipeline."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from viola_rl.data.writer import DemoWriter

__all__ = ["write_synthetic"]


def write_synthetic(
    path: str | os.PathLike,
    lengths: Sequence[int],
    *,
    image_size: int = 32,
    action_dim: int = 4,
    num_proposals: int = 0,
    seed: int = 0,
    color_aug: bool = False,
) -> Path:
    """Write a random robomimic-layout dataset (for tests and benchmarks of the data pipeline).

    Step ``t`` of demo ``i`` has ``robot0_joint_pos[:, 0] == 1000 * i + t`` so windows can be checked.
    """
    rng = np.random.default_rng(seed)
    writer = DemoWriter(
        path, env_args={"env_name": "synthetic", "type": 1, "env_kwargs": {"task": "synthetic"}}
    )
    for i, t in enumerate(lengths):
        joint = rng.normal(size=(t, 7))
        joint[:, 0] = 1000 * i + np.arange(t)
        obs: dict[str, np.ndarray] = {
            "agentview_image": rng.integers(0, 256, (t, image_size, image_size, 3), dtype=np.uint8),
            "robot0_eye_in_hand_image": rng.integers(0, 256, (t, image_size, image_size, 3), dtype=np.uint8),
            "robot0_joint_pos": joint,
            "robot0_gripper_qpos": rng.normal(size=(t, 2)),
        }
        if num_proposals:
            xy = rng.uniform(0, image_size / 2, (t, num_proposals, 2))
            wh = rng.uniform(2, image_size / 2, (t, num_proposals, 2))
            obs["proposals"] = np.concatenate([xy, xy + wh], -1).astype(np.float32)
            obs["proposal_scores"] = rng.uniform(size=(t, num_proposals)).astype(np.float32)
        dones = np.zeros(t, dtype=np.int64)
        dones[-1] = 1
        writer.add(
            {
                "obs": obs,
                "actions": rng.uniform(-1, 1, (t, action_dim)).astype(np.float32),
                "rewards": dones.astype(np.float64),
                "dones": dones,
                "states": rng.normal(size=(t, 10)),
                "model_file": "<mujoco/>",
            },
            key=f"demo_{i:06d}",
        )
    return writer.finalize(color_aug=color_aug, seed=seed)
