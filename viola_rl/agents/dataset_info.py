"""What an agent needs to know about its demo file before it builds a policy.

:func:`read_dataset_info` reads a robomimic HDF5 file's first training demo and attributes once: sizes the
policy is built with (image size, action and proprio sizes, K proposals), the train / held-out demo names, and
the provenance a checkpoint records so acting can match training (the proposal source and the render quality
of the frames).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from viola_rl.agents.observations import IMAGE_KEYS, PROPRIO_KEYS

__all__ = ["read_dataset_info"]


def _attr_str(value: Any) -> str | None:
    if value is None:
        return None
    return value.decode() if isinstance(value, bytes) else str(value)


def _render_quality(env_kwargs: Mapping[str, Any]) -> str | None:
    """The render quality a dataset's frames were made with: its ``env_kwargs`` say; a file of one of the
    project's tasks written before render qualities existed was rendered with robosuite's full meshes; for
    other envs it is unknown (None)."""
    from viola_envs.core import TASKS

    quality = env_kwargs.get("render_quality")
    if quality is None and env_kwargs.get("task") in TASKS:
        quality = "full"
    return quality


def read_dataset_info(path: str | os.PathLike) -> dict[str, Any]:
    """Image size, action/proprio sizes, K and split names of a robomimic HDF5 file."""
    from viola_rl.data.hdf5 import DatasetError, demo_names, obs_problem, open_dataset, read_env_args

    with open_dataset(path) as f:
        names = demo_names(f, "train") if "mask" in f and "train" in f["mask"] else demo_names(f)
        if not names:
            raise DatasetError(f"{path}: no demo_<i> groups in data/; collect demos with `viola-rl collect`")
        demo = f["data"][names[0]]
        if "actions" not in demo or "obs" not in demo:
            raise DatasetError(
                f"{path}: data/{names[0]} has no 'actions' or 'obs'; pass a dataset written by `viola-rl collect`"
            )
        obs = demo["obs"]
        missing = [k for k in (*IMAGE_KEYS, *PROPRIO_KEYS) if k not in obs]
        if missing:
            raise DatasetError(
                f"{path}: demos lack observation keys {missing} (have {sorted(obs.keys())}); collect the "
                "dataset with the task's cameras and proprioception (`viola-rl collect`)"
            )
        for key in (*IMAGE_KEYS, "proposals"):
            problem = obs_problem(key, obs[key].shape, obs[key].dtype) if key in obs else None
            if problem is not None:
                raise DatasetError(f"{path}: data/{names[0]}/{problem}")
        env_args = read_env_args(f)
        valid = demo_names(f, "valid") if "mask" in f and "valid" in f["mask"] else []
        return {
            "names": names,
            "valid_names": [n for n in valid if n not in set(names)],
            "image_size": int(obs[IMAGE_KEYS[0]].shape[1]),
            "action_dim": int(f["data"][names[0]]["actions"].shape[-1]),
            "joint_dim": int(obs[PROPRIO_KEYS[0]].shape[-1]),
            "gripper_dim": int(obs[PROPRIO_KEYS[1]].shape[-1]),
            "num_proposals": int(obs["proposals"].shape[1]) if "proposals" in obs else None,
            "proposal_source": _attr_str(f["data"].attrs.get("proposal_source")),
            "task": env_args.get("env_kwargs", {}).get("task"),
            "render_quality": _render_quality(env_args.get("env_kwargs", {})),
        }
