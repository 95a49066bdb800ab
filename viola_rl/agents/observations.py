"""Observation adapters: what :meth:`viola_rl.VIOLA.predict` accepts, checked and converted for the policy.

Observations are a dict (numpy arrays or torch tensors) or a TensorDict with the TorchRL env's keys:
``agentview_image`` and ``robot0_eye_in_hand_image`` uint8, either CHW ``(3, H, W)`` (TorchRL env, datasets) or
HWC ``(H, W, 3)`` (robosuite / ``viola_envs``), ``robot0_joint_pos`` (7,), ``robot0_gripper_qpos`` (2,), and
optionally ``proposals`` (K, 4) XYXY pixels; without ``proposals`` the agent runs its proposal module (the
shipped sim-pretrained RPN whose weights made the training demos' proposals, see
:meth:`viola_rl.VIOLA.get_proposal_module`) on the agentview image. A leading batch dimension (N environments)
is optional on every key. Other keys are ignored.

Every mismatch (a missing key, a wrong dtype or shape, entries that disagree on N) raises with the expected
layout in the message, so a wrongly wired env fails at its first step rather than acting on garbage.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from viola_rl.keys import IMAGE_KEYS, PROPRIO_KEYS
from viola_rl.modules import PolicyConfig

__all__ = ["IMAGE_KEYS", "PROPRIO_KEYS", "episode_starts", "is_single", "prepare_observation"]


def is_single(observation: Any) -> bool:
    """Whether ``observation`` is one environment's (no leading env dimension), so one action is returned."""
    img = observation.get("agentview_image") if hasattr(observation, "get") else None
    if isinstance(observation, TensorDictBase):
        return observation.batch_dims == 0
    return img is not None and np.ndim(img) == 3


def episode_starts(episode_start: Any, n: int, device: torch.device) -> torch.Tensor:
    """``episode_start`` (None, a bool, or one bool per environment) as an (n,) bool tensor on ``device``."""
    if episode_start is None:
        return torch.zeros(n, dtype=torch.bool, device=device)
    starts = torch.as_tensor(np.asarray(episode_start, dtype=bool).reshape(-1), device=device)
    if starts.numel() == 1:
        starts = starts.expand(n).clone()
    if starts.shape != (n,):
        raise ValueError(
            f"episode_start must be a bool or ({n},) bools for {n} environments, got {tuple(starts.shape)}"
        )
    return starts


def _as_tensor(value: Any, key: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value.detach()
    try:
        return torch.from_numpy(np.ascontiguousarray(np.asarray(value)))
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"observation[{key!r}] must be a numpy array or torch tensor, got {type(value)}"
        ) from e


def _image(value: Any, key: str, size: int) -> torch.Tensor:
    x = _as_tensor(value, key)
    expected = f"(3, {size}, {size}) or ({size}, {size}, 3) uint8, optionally with a leading env dimension"
    if x.dtype != torch.uint8:
        raise TypeError(f"observation[{key!r}] must be uint8 images {expected}; got dtype {x.dtype}")
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4:
        raise ValueError(f"observation[{key!r}] must be {expected}; got shape {tuple(x.shape)}")
    if x.shape[1:] == (3, size, size):
        return x
    if x.shape[1:] == (size, size, 3):
        return x.permute(0, 3, 1, 2).contiguous()
    raise ValueError(f"observation[{key!r}] must be {expected}; got shape {tuple(x.shape)}")


def _vector(value: Any, key: str, dim: int) -> torch.Tensor:
    x = _as_tensor(value, key).float()
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[-1] != dim:
        raise ValueError(f"observation[{key!r}] must have shape ({dim},) or (N, {dim}); got {tuple(x.shape)}")
    return x


def prepare_observation(
    observation: Any,
    config: PolicyConfig,
    *,
    needs_proposals: bool,
    device: torch.device,
    propose: Callable[[torch.Tensor], torch.Tensor],
) -> TensorDict:
    """``observation`` (see the module docstring) as an (N,) TensorDict on ``device``: CHW uint8 images, float
    proprio and, when ``needs_proposals``, the top-K ``proposals``, given or made by ``propose`` (agentview
    images in, (N, K, 4) boxes out)."""
    if not (isinstance(observation, (Mapping, TensorDictBase))):
        raise TypeError(
            f"observation must be a dict or TensorDict of arrays, got {type(observation).__name__}"
        )
    keys = set(observation.keys())
    missing = [k for k in (*IMAGE_KEYS, *PROPRIO_KEYS) if k not in keys]
    if missing:
        raise KeyError(
            f"observation is missing {missing}; expected images {IMAGE_KEYS} and proprio {PROPRIO_KEYS} "
            f"(+ optional 'proposals'); got keys {sorted(map(str, keys))}"
        )
    s = config.image_size
    out = {k: _image(observation[k], k, s) for k in IMAGE_KEYS}
    out[PROPRIO_KEYS[0]] = _vector(observation[PROPRIO_KEYS[0]], PROPRIO_KEYS[0], config.joint_dim)
    out[PROPRIO_KEYS[1]] = _vector(observation[PROPRIO_KEYS[1]], PROPRIO_KEYS[1], config.gripper_dim)
    n = out[IMAGE_KEYS[0]].shape[0]
    bad = {k: v.shape[0] for k, v in out.items() if v.shape[0] != n}
    if bad:
        raise ValueError(f"observation entries disagree on the number of environments ({n} images): {bad}")
    out = {k: v.to(device) for k, v in out.items()}
    if needs_proposals:
        k = config.num_proposals
        if "proposals" in keys:
            p = _as_tensor(observation["proposals"], "proposals").float()
            p = p[None] if p.ndim == 2 else p
            if p.shape != (n, k, 4):
                raise ValueError(
                    f"observation['proposals'] must be ({k}, 4) or ({n}, {k}, 4) XYXY pixel boxes "
                    f"(K = num_proposals = {k}); got {tuple(p.shape)}"
                )
            out["proposals"] = p.to(device)
        else:
            out["proposals"] = propose(out[IMAGE_KEYS[0]]).float().to(device)
    return TensorDict(out, batch_size=[n], device=device)


def propose_boxes(
    agentview: torch.Tensor, get_module: Callable[[], torch.nn.Module], proposal_image_size: int | None
) -> torch.Tensor:
    """Proposals (N, K, 4) for (N, 3, H, W) workspace frames from ``get_module()``'s module. Refused when the
    training demos' proposals were made on frames of another size (``proposal_image_size``): the boxes would
    differ from the ones training saw."""
    size = int(agentview.shape[-1])
    if proposal_image_size is not None and proposal_image_size != size:
        raise ValueError(
            f"this policy's training proposals were made on {proposal_image_size} px workspace frames, "
            f"but the observation has {size} px frames and no 'proposals'; proposing on these would give "
            "other boxes than training saw. Act through an env that proposes on its own "
            f"{proposal_image_size} px frames (viola_rl.envs.make_env_from_args(..., "
            "proposal_module=agent.get_proposal_module(), proposal_image_size=agent.proposal_image_size), "
            "as `viola-rl eval-env` does), or pass 'proposals' made on them, scaled to the policy's frames"
        )
    out = get_module()(TensorDict({"agentview_image": agentview}, batch_size=agentview.shape[:1]))
    return out.get("proposals") if isinstance(out, TensorDictBase) else out
