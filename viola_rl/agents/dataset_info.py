"""What an agent needs to know about its demo file before it builds a policy.

:func:`read_dataset_info` reads a robomimic HDF5 file's first training demo and attributes once: sizes the
policy is built with (image size, action and proprio sizes, K proposals), the train / held-out demo names, the
file keys that are the policy's inputs (:class:`~viola_rl.keys.ObsKeys`), the env it names (``env_args``), and
the provenance a checkpoint records so acting can match training (the proposal source, the size of the frames
the proposals were made on, and the render quality of the frames).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from viola_rl.keys import ObsKeys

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


def read_dataset_info(
    path: str | os.PathLike, obs_keys: ObsKeys | None = None, *, check_env: bool = True
) -> dict[str, Any]:
    """Image size, action/proprio sizes, K, split names and input keys of a robomimic HDF5 file.

    ``obs_keys`` says which of the file's keys are the policy's inputs (default: detected from the file,
    :func:`viola_rl.data.describe.detect_obs_keys`). Every problem that would stop training (missing keys,
    wrong dtypes, mixed image sizes, actions the env named by ``env_args`` cannot take, an env robosuite does
    not have) raises one :class:`~viola_rl.data.hdf5.DatasetError` listing them all, before anything is built."""
    from viola_rl.data.describe import describe, require_trainable
    from viola_rl.data.hdf5 import demo_names, open_dataset

    with open_dataset(path) as f:
        names = demo_names(f, "train") if "mask" in f and "train" in f["mask"] else demo_names(f)
        valid = demo_names(f, "valid") if "mask" in f and "valid" in f["mask"] else []
        attrs = dict(f["data"].attrs)
    valid = [n for n in valid if n not in set(names)]
    d = require_trainable(describe(path, obs_keys, names=names + valid, check_env=check_env))
    env_kwargs = d.env_args.get("env_kwargs", {})
    return {
        "names": names,
        "valid_names": valid,
        "image_size": d.image_size,
        "image_sizes": dict(d.image_sizes),
        "action_dim": d.action_dim,
        "joint_dim": d.arm_dim,
        "gripper_dim": d.gripper_dim,
        "num_proposals": d.num_proposals,
        "proposal_source": _attr_str(attrs.get("proposal_source")),
        # the proposals were made on the workspace frames as the file stores them: acting proposes at this size
        "proposal_image_size": d.image_size if d.num_proposals else None,
        "task": d.project_task,
        "env_args": d.env_args,
        "obs_keys": d.obs_keys,
        "render_quality": _render_quality(env_kwargs),
    }
