"""The model file: what :meth:`viola_rl.VIOLA.save` writes and :meth:`~viola_rl.VIOLA.load` /
:meth:`~viola_rl.VIOLA.load_weights` read.

One ``torch.save`` dict of plain tensors and containers (``torch.load(weights_only=True)`` reads it), tagged
``"format": FORMAT``: ``policy`` (the state dict on the CPU), ``policy_config`` (the family's config with its
``"type"``, :meth:`viola_rl.modules.PolicyConfig.to_dict`) and ``train_config`` (as plain dicts, enough to
rebuild the network), ``task``, ``dataset`` (its path), ``proposal_source`` and
``render_quality`` (what acting must match), ``proposal_image_size`` (the side of the workspace frames the
training demos' proposals were made on: acting proposes on frames of that size), ``obs_keys`` and ``env_args`` (the dataset's input keys and the env
it names), ``cnn_autocast_at_runtime`` (see
:func:`viola_rl.hardware.saved_policy_config`) and ``best`` (the selected training step and its loss, or None).
Files written before a key existed still load: the readers here and in :mod:`viola_rl.hardware` /
:mod:`viola_rl.proposals.rpn` fall back for each missing one. Files of format 1 (one ``policy_config`` dict of
every family's fields) are read as format 2 by :func:`~viola_rl.modules.saved.read_model_file`, which keeps the
fields of the file's family.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch import nn

from viola_rl.agents.dataset_info import read_dataset_info
from viola_rl.agents.presets import TrainConfig
from viola_rl.atomic import atomic_torch_save
from viola_rl.modules import PolicyConfig
from viola_rl.modules.saved import FORMAT, CheckpointError, load_weights_only, read_model_file

__all__ = [
    "FORMAT",
    "policy_config_dict",
    "read_model_file",
    "read_policy_weights",
    "saved_proposal_image_size",
    "saved_render_quality",
    "write_model_file",
]


def policy_config_dict(config: PolicyConfig) -> dict[str, Any]:
    """``config`` as a plain dict (its fields, tuples as lists, and ``"type"``), as model files and trainer
    checkpoints store it."""
    return config.to_dict()


def write_model_file(
    path: str | os.PathLike,
    policy: nn.Module,
    policy_config: PolicyConfig,
    train_config: TrainConfig,
    *,
    task: str | None,
    dataset: str | os.PathLike | None,
    proposal_source: str | None,
    render_quality: str | None,
    best: Mapping[str, Any] | None,
    obs_keys: Mapping[str, Any] | None = None,
    env_args: Mapping[str, Any] | None = None,
    proposal_image_size: int | None = None,
) -> Path:
    """Write a model file to ``path`` atomically; returns the path."""
    payload = {
        "format": FORMAT,
        "policy": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
        "policy_config": policy_config_dict(policy_config),
        "train_config": train_config.to_dict(),
        "task": task,
        "dataset": None if dataset is None else str(dataset),
        "proposal_source": proposal_source,
        "proposal_image_size": None if proposal_image_size is None else int(proposal_image_size),
        "render_quality": render_quality,
        # policy_config's cnn_autocast follows cnn_autocast_for (None = decided from the hardware at run time)
        "cnn_autocast_at_runtime": True,
        "best": None if best is None else dict(best),
        # which file keys are the policy's inputs, and the env the dataset names (foreign datasets)
        "obs_keys": None if obs_keys is None else dict(obs_keys),
        "env_args": None if env_args is None else dict(env_args),
    }
    return atomic_torch_save(payload, path)


def saved_render_quality(data: Mapping[str, Any]) -> str | None:
    """The render quality a model file's policy was trained on; files saved before model files recorded it
    take their dataset's (``"full"``, the only quality then, when the dataset is gone too)."""
    quality = data.get("render_quality")
    if quality is None and "render_quality" not in data:
        dataset = data.get("dataset")
        if dataset is not None and Path(dataset).exists():
            quality = read_dataset_info(dataset).get("render_quality")
        quality = quality or "full"
    return quality


def saved_proposal_image_size(data: Mapping[str, Any]) -> int | None:
    """The side of the frames a model file's training proposals were made on; files saved before model files
    recorded it take their dataset's when it is still there, else None (acting proposes on the frames it
    gets, as it did then)."""
    if "proposal_image_size" in data:
        return data["proposal_image_size"]
    dataset = data.get("dataset")
    if dataset is not None and Path(dataset).exists():
        return read_dataset_info(dataset, check_env=False).get("proposal_image_size")
    return None


def read_policy_weights(
    path: str | os.PathLike, policy_config: PolicyConfig, policy: str | None = None
) -> dict[str, Any]:
    """The contents of a file holding weights for a ``policy`` (``"viola"``, ``"bc"``, ...; None: not checked)
    built from ``policy_config``: a model file, or a trainer checkpoint (``best.pt``, ``last.pt``,
    ``checkpoints/step_<N>.pt``, whose ``extra`` holds the policy config). ``ValueError`` when it holds no
    weights, was made by another policy type or records another architecture (``cnn_autocast`` is a runtime
    choice and may differ). Files written before each family had its own config record every family's fields
    and no ``"type"``: only the fields of ``policy_config``'s family are compared."""
    data = load_weights_only(path, "policy weights file", "pass a VIOLA.save or Trainer checkpoint file")
    if not isinstance(data, dict) or not isinstance(data.get("policy"), Mapping):
        raise CheckpointError(f"{path} holds no policy weights (expected a VIOLA.save or Trainer checkpoint)")
    kind = (data.get("train_config") or {}).get("policy") or (data.get("extra") or {}).get("policy")
    if policy is not None and kind is not None and kind != policy:
        raise CheckpointError(
            f"{path} holds the weights of a policy={kind!r} agent, not {policy!r}; load it as its own agent "
            "with ImitationAgent.load (model files), or into an agent built with the same policy"
        )
    saved = data.get("policy_config") or (data.get("extra") or {}).get("policy_config")
    if saved is not None:
        mine = policy_config_dict(policy_config)
        skip = {"cnn_autocast"} | ({"type"} if "type" not in saved else set())
        differ = sorted(k for k in set(mine) - skip if saved.get(k) != mine[k])
        if "type" in saved:  # a file of this layout: a field only one side has differs too
            differ = sorted({*differ, *(set(saved) - set(mine))})
        if differ:
            raise CheckpointError(
                f"{path} was trained with another policy config ({', '.join(differ)} differ); "
                "load it with the model file of its own run"
            )
    return data
