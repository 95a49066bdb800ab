"""A file's (or an env's) own observation keys and image sizes, as the policy's inputs.

The policy reads four inputs under fixed keys (:mod:`viola_rl.keys`); :class:`~viola_rl.keys.ObsKeys` says
which of a file's keys fill them. :func:`policy_inputs` maps one observation (numpy or torch, with or without a
leading time / env dimension) onto them: the two cameras renamed, the arm and gripper keys concatenated, the
images resized to the policy's size (bilinear, antialiased, back to uint8) and proposal boxes scaled with them.
Training windows (:func:`load_policy_inputs`) and the TorchRL env over a foreign robosuite env
(:class:`viola_rl.envs.ViolaEnv` with ``obs_keys``) both go through it, so the policy sees the same pixels in
training and acting.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict

from viola_rl.data.hdf5 import _demo_sort_key, iter_demos, obs_stats
from viola_rl.keys import AGENTVIEW, EYE_IN_HAND, GRIPPER_QPOS, JOINT_POS, PROPOSALS, ObsKeys

__all__ = ["load_policy_inputs", "policy_inputs", "proprio_stats", "resize_images"]


def resize_images(images: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 ``(..., 3, H, W)`` -> uint8 ``(..., 3, size, size)`` (bilinear, antialiased); unchanged if equal."""
    if images.shape[-2:] == (size, size):
        return images
    lead = images.shape[:-3]
    x = images.reshape(-1, *images.shape[-3:]).float()
    y = torch.nn.functional.interpolate(
        x, size=(size, size), mode="bilinear", antialias=True, align_corners=False
    )
    return y.round_().clamp_(0, 255).to(torch.uint8).reshape(*lead, 3, size, size)


def _chw(x: torch.Tensor) -> torch.Tensor:
    """HWC uint8 (as files and robosuite store images) -> CHW; CHW passes."""
    return x.movedim(-1, -3) if x.shape[-1] == 3 else x


def policy_inputs(obs: Mapping[str, Any], keys: ObsKeys, image_size: int, *, chw: bool = False) -> dict:
    """``obs`` (the file's / env's keys) as the policy's inputs at ``image_size`` (see the module docstring).

    ``chw``: images are already ``(..., 3, H, W)`` (as :func:`viola_rl.data.hdf5.iter_demos` returns them);
    else ``(..., H, W, 3)``. ``proposals`` (XYXY pixels of the workspace image) are scaled with it."""

    def tensor(key: str) -> torch.Tensor:
        value = obs[key]
        return value if isinstance(value, torch.Tensor) else torch.as_tensor(value)

    work = tensor(keys.workspace)
    work = work if chw else _chw(work)
    out = {
        AGENTVIEW: resize_images(work, image_size),
        EYE_IN_HAND: resize_images(tensor(keys.wrist) if chw else _chw(tensor(keys.wrist)), image_size),
        JOINT_POS: torch.cat([tensor(k).float() for k in keys.arm], -1),
        GRIPPER_QPOS: torch.cat([tensor(k).float() for k in keys.gripper], -1),
    }
    if PROPOSALS in obs:
        h, w = work.shape[-2:]
        scale = torch.tensor([image_size / w, image_size / h] * 2)
        out[PROPOSALS] = tensor(PROPOSALS).float() * scale
    return out


def load_policy_inputs(
    path: str | os.PathLike, names: Sequence[str], keys: ObsKeys, image_size: int, *, proposals: bool
) -> TensorDict:
    """The demos ``names`` of ``path`` as one flat TensorDict ``[N]`` of policy inputs, ``action``,
    ``episode`` and ``step`` (what :class:`viola_rl.data.sampler.SequenceDataset` takes)."""
    file_keys = [*keys.file_keys()] + ([PROPOSALS] if proposals else [])
    parts = []
    for name, td in iter_demos(path, file_keys, split=list(names), extra_keys=()):
        mapped = policy_inputs(td, keys, image_size, chw=True)
        mapped["action"], mapped["step"] = td["action"], td["step"]
        mapped["episode"] = torch.full((td.shape[0],), _demo_sort_key(name), dtype=torch.int64)
        parts.append(TensorDict(mapped, batch_size=td.batch_size))
    return torch.cat(parts, 0)


def proprio_stats(path: str | os.PathLike, keys: ObsKeys, names: Sequence[str]) -> dict[str, torch.Tensor]:
    """Mean and std of the arm and gripper inputs over the demos ``names`` (per concatenated dimension)."""
    stats = obs_stats(path, keys.low_dim, names)
    out = {}
    for part, group in (("joint", keys.arm), ("gripper", keys.gripper)):
        out[f"{part}_mean"] = torch.cat([torch.from_numpy(stats[k][0]) for k in group])
        out[f"{part}_std"] = torch.cat([torch.from_numpy(stats[k][1]) for k in group])
    return out
