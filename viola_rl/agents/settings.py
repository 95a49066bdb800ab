"""How :class:`viola_rl.VIOLA`'s keyword arguments become its two configs.

An agent is built from a preset (:class:`~viola_rl.agents.presets.TrainConfig`, the run) and its family's
config (the network: ``VIOLAConfig``, ``VIOLAPatchConfig``, ``BCConfig`` or ``BCRNNConfig``,
:data:`viola_rl.modules.POLICY_CONFIGS`). :func:`split_hyperparameters` sorts the constructor's
``**hyperparameters`` into the two (each name has one home: a network setting such as ``image_size`` or
``history`` is a policy config field, which a preset sets in its ``model`` dict); :func:`make_policy_config`
fills the family's config from the preset's ``model`` dict (the entries the family has: a preset is shared by
every family), the explicit settings (refused where the family lacks them), the demo file
(:func:`~viola_rl.agents.dataset_info.read_dataset_info`) and the env, and refuses a dataset the network cannot
train on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from viola_rl.agents.presets import TrainConfig
from viola_rl.hardware import cnn_autocast_for
from viola_rl.modules import PolicyConfig
from viola_rl.modules.config import all_policy_fields, policy_config_class

__all__ = ["fix_family", "make_policy_config", "split_hyperparameters"]


def split_hyperparameters(hp: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``hp`` as (TrainConfig fields, policy settings of any family); a name that is neither raises
    ``TypeError`` (whether the agent's family has a policy setting is :func:`make_policy_config`'s check)."""
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    model_fields = all_policy_fields()
    train, model = {}, {}
    for key, value in hp.items():
        if key in train_fields:
            train[key] = value
        elif key in model_fields:
            model[key] = value
        else:
            raise TypeError(
                f"unknown hyperparameter {key!r}; training settings: {sorted(train_fields)}; "
                f"model settings: {sorted(model_fields)}"
            )
    return train, model


def make_policy_config(
    cfg: TrainConfig,
    model_hp: Mapping[str, Any],
    info: Mapping[str, Any],
    *,
    env: Any = None,
    dataset: Any = None,
    where: str = "",
) -> PolicyConfig:
    """The network's config, of the class of ``cfg.policy``'s family: each setting from ``model_hp`` (the
    explicit ones: a setting the family lacks raises ``TypeError``, ``where`` says where it was given), else
    the preset's ``model`` dict (its entries the family has), else the class's default; action and proprio
    sizes from the dataset (``info``, empty without one), else the env's action size, else OSC_POSITION's.
    ``random_erasing`` (VIOLA and VIOLA-Patch) records what the trainer applies; BC / BC-RNN have none and
    train without it; BC-RNN's ``rnn_horizon`` defaults to ``history``.

    A dataset's frames of another size than ``image_size`` are resized to it when windows are loaded.
    Raises ``ValueError`` when the dataset (``dataset`` names it in the message) has fewer proposals per frame
    than a VIOLA policy needs (K is set per run: ``num_proposals``)."""
    cls = policy_config_class(cfg.policy)
    cls.check_fields(model_hp, where)
    kwargs: dict[str, Any] = {**cls.own_values(cfg.model), **model_hp}
    kwargs.setdefault("cnn_autocast", cnn_autocast_for(cfg.precision))
    for key in ("action_dim", "joint_dim", "gripper_dim"):
        if info.get(key) is not None:
            kwargs.setdefault(key, info[key])
    if "action_dim" not in kwargs and env is not None:
        kwargs["action_dim"] = int(getattr(env, "task_env", env).action_dim)
    if "action_dim" not in kwargs:
        kwargs["action_dim"] = 4  # OSC_POSITION, the authors' controller
    config = cls(**kwargs)  # frames of another size than image_size: resized (viola_rl.data.inputs)
    k, k_data = config.num_proposals, info.get("num_proposals")  # K: VIOLA only (None for the others)
    if k is not None and info and (k_data is None or k_data < k):
        raise ValueError(
            f"dataset {dataset} has {k_data} proposals per frame, the policy needs "
            f"{k}; run `viola-rl propose` on it or lower num_proposals"
        )
    return config


def fix_family(
    name: str, family: str, preset: Any, hp: dict[str, Any], classes: Mapping[str, str]
) -> tuple[Any, dict[str, Any]]:
    """The preset and keywords of the agent class ``name``, which trains ``family`` only: a ``policy=``
    naming another family is refused (pointing at its class in ``classes``: family -> class name), and a
    TrainConfig's ``policy`` field gives way to the class unless it names another family."""
    asked = hp.get("policy", family)
    if asked != family:
        hint = f"viola_rl.{classes[asked]}(...)" if asked in classes else "ImitationAgent(..., policy=...)"
        raise ValueError(f"{name} trains the {family!r} policy, not policy={asked!r}: use {hint}")
    if isinstance(preset, TrainConfig):
        if preset.policy not in (family, "viola"):  # "viola": the field's default
            raise ValueError(
                f"{name} trains the {family!r} policy, but the TrainConfig says policy={preset.policy!r}: "
                "use ImitationAgent(..., config) or that family's class"
            )
        preset = preset.replace(policy=family)
    return preset, {**hp, "policy": family}
