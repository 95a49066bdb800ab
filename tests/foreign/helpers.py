"""A robomimic-layout file with a foreign layout (camera and proprio names this project does not use), written
with h5py alone, as another tool would write it."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np


def write_foreign(
    path: Path,
    lengths=(12, 9),
    *,
    size: int = 20,
    sizes: dict[int, int] | None = None,
    action_dim: int = 7,
    env_name: str = "Lift",
    image_dtype=np.uint8,
    drop: tuple[str, ...] = (),
    proposals: int = 0,
) -> Path:
    """Demos with cameras ``frontview_image`` / ``robot0_wrist_image``, proprio ``eef_pos`` + ``eef_quat`` and
    ``gripper_pos``; ``sizes`` gives some demos another image size, ``drop`` leaves keys out."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        names = []
        for i, t in enumerate(lengths):
            s = (sizes or {}).get(i, size)
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = t
            g.attrs["model_file"] = "<mujoco/>"
            obs = {
                "frontview_image": rng.integers(0, 256, (t, s, s, 3)).astype(image_dtype),
                "robot0_wrist_image": rng.integers(0, 256, (t, s, s, 3)).astype(image_dtype),
                "eef_pos": rng.normal(size=(t, 3)),
                "eef_quat": rng.normal(size=(t, 4)),
                "gripper_pos": rng.normal(size=(t, 1)),
            }
            if proposals:
                xy = rng.uniform(0, s / 2, (t, proposals, 2))
                obs["proposals"] = np.concatenate([xy, xy + s / 4], -1).astype(np.float32)
            for k, v in obs.items():
                if k not in drop:
                    g.create_dataset(f"obs/{k}", data=v)
                    g.create_dataset(f"next_obs/{k}", data=v)
            g.create_dataset("actions", data=rng.uniform(-1, 1, (t, action_dim)).astype(np.float32))
            g.create_dataset("rewards", data=np.eye(1, t, t - 1)[0])
            g.create_dataset("dones", data=np.eye(1, t, t - 1)[0].astype(np.int64))
            g.create_dataset("states", data=rng.normal(size=(t, 32)))
            names.append(f"demo_{i}")
        data.attrs["total"] = sum(lengths)
        data.attrs["env_args"] = json.dumps({"env_name": env_name, "type": 1, "env_kwargs": {}})
        f.create_dataset("mask/train", data=np.array(names, dtype="S"))
        f.create_dataset("mask/valid", data=np.array([], dtype="S"))
    return path


#: which keys of :func:`write_foreign`'s files are the policy's inputs
FOREIGN_KEYS = dict(workspace="frontview_image", wrist="robot0_wrist_image", arm=["eef_pos", "eef_quat"],
                    gripper=["gripper_pos"])  # fmt: skip
