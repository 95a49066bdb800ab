"""How :class:`viola_rl.VIOLA`'s keyword arguments become its two configs.

An agent is built from a preset (:class:`~viola_rl.agents.presets.TrainConfig`, the run) and a
:class:`~viola_rl.modules.PolicyConfig` (the network). :func:`split_hyperparameters` sorts the constructor's
``**hyperparameters`` into the two (each name has one home: a network setting such as ``image_size`` or
``history`` is a PolicyConfig field, which a preset sets in its ``model`` dict); :func:`make_policy_config`
fills the network's settings from the preset's ``model`` dict, the demo file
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

__all__ = ["fix_family", "make_policy_config", "split_hyperparameters"]

_DEFAULTS = PolicyConfig()


def split_hyperparameters(hp: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``hp`` as (TrainConfig fields, PolicyConfig fields); a name that is neither raises ``TypeError``."""
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    model_fields = {f.name for f in dataclasses.fields(PolicyConfig)}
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
) -> PolicyConfig:
    """The network's config: each setting from ``model_hp``, else the preset's ``model`` dict (image size, K,
    history, ...), else PolicyConfig's default; action and proprio sizes from the dataset (``info``, empty
    without one), else the env's action size, else OSC_POSITION's. ``random_erasing`` records what the
    trainer applies: the setting (default on) for VIOLA and VIOLA-Patch, off for BC / BC-RNN.

    A dataset's frames of another size than ``image_size`` are resized to it when windows are loaded.
    Raises ``ValueError`` when the dataset (``dataset`` names it in the message) has fewer proposals per frame
    than a VIOLA policy needs (K is set per run: ``num_proposals``)."""
    kwargs: dict[str, Any] = {**cfg.model, **model_hp}
    # BC-RNN trains on windows as long as the chunks it acts in (robomimic: seq_length = rnn.horizon); one
    # number, the window length T, unless rnn_horizon is set on purpose
    kwargs.setdefault("rnn_horizon", kwargs.get("history", _DEFAULTS.history))
    # the paper used random erasing for VIOLA and its variants only (it hurt BC-RNN); record what is applied
    erasing = bool(kwargs.get("random_erasing", _DEFAULTS.random_erasing))
    kwargs["random_erasing"] = erasing and cfg.policy in ("viola", "patch")
    kwargs.setdefault("cnn_autocast", cnn_autocast_for(cfg.precision))
    for key in ("action_dim", "joint_dim", "gripper_dim"):
        if info.get(key) is not None:
            kwargs.setdefault(key, info[key])
    if "action_dim" not in kwargs and env is not None:
        kwargs["action_dim"] = int(getattr(env, "task_env", env).action_dim)
    if "action_dim" not in kwargs:
        kwargs["action_dim"] = 4  # OSC_POSITION, the authors' controller
    kwargs.setdefault("image_size", _DEFAULTS.image_size)  # other frame sizes: resized (viola_rl.data.inputs)
    k = kwargs.setdefault("num_proposals", _DEFAULTS.num_proposals)
    k_data = info.get("num_proposals")
    if cfg.policy == "viola" and info and (k_data is None or k_data < k):
        raise ValueError(
            f"dataset {dataset} has {k_data} proposals per frame, the policy needs "
            f"{k}; run `viola-rl propose` on it or lower num_proposals"
        )
    return PolicyConfig(**kwargs)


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
