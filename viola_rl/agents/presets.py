"""Training presets: the paper's settings, a CPU-sized variant, and a smoke-test variant.

A preset is a :class:`TrainConfig`. ``get_preset(name, task=..., **overrides)`` returns a validated copy;
unknown override names raise ``TypeError`` listing the valid ones.

One home per setting. The network's sizes and switches (``image_size``, ``num_proposals``, ``history``,
``channels_last``, ``random_erasing``, ...) are fields of the policy family's config class
(:data:`viola_rl.modules.POLICY_CONFIGS`: ``VIOLAConfig``, ``VIOLAPatchConfig``, ``BCConfig``, ``BCRNNConfig``)
and nothing else: they fix the weights' shapes or are recorded with the weights, so the model file's
``policy_config`` is their record, and every reader after the build (sampler window, acting history,
augmentation, proposal module) reads ``agent.policy_config``. ``random_erasing`` is a training augmentation, but
the ablation it names is a property of the trained policy (results tables read it from the model), so it lives
with the network too, as what the trainer applies: a VIOLA / VIOLA-Patch setting (on unless switched off); BC and
BC-RNN have no such setting and train without it.

A preset is shared by every family, so its ``model`` dict is too: it may hold any family's settings (a name no
family has is refused), and an agent takes the entries of its own family only (``quick`` sets ``num_proposals``
for VIOLA and ``rnn_hidden`` for BC-RNN). A setting the user gives explicitly (an agent keyword, ``model=``,
``--set``) is checked against the family instead: one it lacks is refused
(:meth:`viola_rl.modules.PolicyConfig.check_fields`). ``get_preset("cpu").model["image_size"] == 64``;
:meth:`TrainConfig.policy_setting` reads one as this config's family builds it. ``TrainConfig`` keeps what
only a training run has (optimiser, length, checkpoints, crop shift, precision, device, evaluation budget).
A policy setting given to :meth:`TrainConfig.replace` / :func:`get_preset` goes into ``model``;
:meth:`TrainConfig.from_dict` moves the five keys that configs written before this layout held at the top level
(:data:`MOVED_TO_MODEL`) into ``model``, so old model files and trainer checkpoints load unchanged.

Why the ``cpu`` preset is sized the way it is: ``examples/bc_sorting.py`` (collect demos, propose, train,
evaluate) must finish in about an hour on a 2-core x86 machine without a GPU.

* ``model``: ``image_size=64``, ``num_proposals=10``, ``history=5``: the two ResNet-18 trunks dominate a step
  and scale with pixels; the paper's proposal recall curve is nearly flat after K = 10 while attention grows with
  (K + 5) * T tokens; a 5-step window halves the CNN and attention cost per sample and still spans 0.25 s at
  20 Hz. The proposal stage upsamples frames to the RPN's 128 px.
* ``lr=1e-3`` and ``proprio_norm=True`` (both off in the paper): with a few thousand steps instead of the
  paper's ~50 epochs, the paper's lr left the gripper's open/close decision mostly wrong on the demos (open
  loop, :mod:`viola_rl.evaluation.open_loop`); the higher lr with normalised proprioception learned it.
* ``eval_horizon`` shorter than the paper's: evaluation is bound by the simulator; the scripted demos take
  fewer steps than the paper's horizon. Reported tables use the paper's horizons (``docs/evaluation.md``).
* ``num_demos=None``: every training demo of the dataset (the file's split holds 10 % out).
* Precision is not part of the preset: under ``precision="auto"`` the CNN trunks run under bf16 autocast only
  where the hardware has bf16 kernels (:func:`viola_rl.hardware.autocast_dtype`, decided when the policy
  runs, so a checkpoint acts in the precision of the machine that loads it). On a loaded machine use one torch
  thread per process: OpenMP threads that spin against other processes slow every one of them down.

The ``paper`` preset keeps every number from the paper and the authors' configuration (128 px, K=20, history
10, 100 demos, 50 epochs, cosine restarted every epoch, checkpoint every 5 epochs); it is GPU-sized.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from viola_rl.modules.config import all_policy_fields, check_known_fields, policy_config_class

__all__ = ["TrainConfig", "PRESETS", "get_preset", "LONG_HORIZON_TASKS", "MOVED_TO_MODEL"]

#: tasks trained with the small gradient-norm clip (0.1) in the paper's configuration.
LONG_HORIZON_TASKS = ("kitchen",)

Schedule = Literal["cosine", "cosine_restarts", "constant"]
Precision = Literal["auto", "bf16", "fp16", "fp32"]

#: network settings that were TrainConfig fields too before they had one home (the policy config); a config dict
#: written then holds them at the top level, and :meth:`TrainConfig.from_dict` moves them into ``model``.
MOVED_TO_MODEL = ("image_size", "num_proposals", "history", "random_erasing", "channels_last")
_MODEL_FIELDS = all_policy_fields()


@dataclass
class TrainConfig:
    """Every setting of one training run. Plain values only, so it round-trips through JSON."""

    policy: Literal["viola", "bc", "bc_rnn", "patch"] = "viola"
    """Which actor to build (`viola_rl.modules` builders)."""
    num_demos: int | None = None
    """Use the first N training demos of the dataset (None: all)."""
    batch_size: int = 16
    lr: float = 1e-4
    weight_decay: float = 1e-4
    lr_min: float = 1e-6
    """Floor of the cosine schedule."""
    lr_schedule: Schedule = "cosine"
    """"cosine" over the whole run, "cosine_restarts" restarted every epoch (authors' config), "constant"."""
    grad_clip: float | None = 10.0
    """Max gradient norm (0.1 for Kitchen); None disables clipping."""
    epochs: float | None = None
    """Training length in passes over the windows of the dataset (used when total_steps is None)."""
    total_steps: int | None = None
    """Training length in optimiser steps (takes precedence over epochs)."""
    checkpoint_every: int | None = None
    """Steps between eval-mode loss passes over the training data (None: every 5 epochs)."""
    checkpoint_batches: int = 32
    """Batches in each checkpoint-selection loss pass (fixed windows, same every time); the held-out loss
    pass (the dataset's ``mask/valid`` demos, when it has them) uses as many."""
    snapshot_every: int | None = None
    """Also keep the weights of every N-th step as ``checkpoints/step_<N>.pt`` (candidates of a training-length
    choice, see ``docs/evaluation.md``); the held-out loss is then measured at those steps too. None: none."""
    log_every: int = 10
    """Steps between logged scalars."""
    crop_pad: int = 4
    """Replicate-pad then random-crop back (pixels); 0 disables."""
    seed: int = 7
    precision: Precision = "auto"
    """"auto": chosen from the hardware (:mod:`viola_rl.hardware`): on CUDA bf16 autocast (fp16 + grad scaler
    where bf16 is unsupported); on CPU no outer autocast, and the CNN trunks run bf16 only where the CPU has
    bf16 kernels (AMX / AVX-512-bf16), else fp32 (the policy config's ``cnn_autocast=None``, decided at run
    time).
    "bf16"/"fp16"/"fp32" force it (the trunks: bf16 / under the step's fp16 autocast / fp32)."""
    compile: bool = False
    """Wrap the loss module in torch.compile."""
    device: str = "auto"
    """"auto" (cuda if available, else cpu), "cpu", "cuda", "cuda:1", ..."""
    model: dict[str, Any] = field(default_factory=dict)
    """The network's settings (image size, K, history, token size, layers, random erasing, ...), shared by every
    family: an agent takes the entries its family's config class has; the class's defaults for the rest."""
    eval_horizon: int | None = None
    """Horizon used by the example's evaluation (None: the task's evaluation horizon)."""
    eval_episodes: int = 50
    """Episodes the example evaluates."""

    def __post_init__(self) -> None:
        check_known_fields(self.model, "TrainConfig.model")
        checks = {
            "batch_size": (self.batch_size >= 1, ">= 1"),
            "lr": (self.lr > 0, "> 0"),
            "weight_decay": (self.weight_decay >= 0, ">= 0"),
            "lr_min": (0 <= self.lr_min <= self.lr, "in [0, lr]"),
            "log_every": (self.log_every >= 1, ">= 1"),
            "checkpoint_batches": (self.checkpoint_batches >= 1, ">= 1"),
            "crop_pad": (self.crop_pad >= 0, ">= 0 (0 disables the shift)"),
        }
        for name, (ok, rule) in checks.items():
            if not ok:
                raise ValueError(
                    f"TrainConfig.{name}={getattr(self, name)!r} is out of range; it must be {rule}"
                )
        choices = {
            "policy": ("viola", "bc", "bc_rnn", "patch"),
            "lr_schedule": ("cosine", "cosine_restarts", "constant"),
            "precision": ("auto", "bf16", "fp16", "fp32"),
        }
        for name, valid in choices.items():
            if getattr(self, name) not in valid:
                raise ValueError(f"TrainConfig.{name}={getattr(self, name)!r}; expected one of {valid}")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError(f"TrainConfig.grad_clip={self.grad_clip!r} must be > 0 or None")
        if self.total_steps is not None and self.total_steps < 1:
            raise ValueError(f"TrainConfig.total_steps={self.total_steps!r} must be >= 1")
        if self.epochs is not None and self.epochs <= 0:
            raise ValueError(f"TrainConfig.epochs={self.epochs!r} must be > 0")
        if self.num_demos is not None and self.num_demos < 1:
            raise ValueError(f"TrainConfig.num_demos={self.num_demos!r} must be >= 1 or None")
        if self.snapshot_every is not None and self.snapshot_every < 1:
            raise ValueError(f"TrainConfig.snapshot_every={self.snapshot_every!r} must be >= 1 or None")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ValueError(f"TrainConfig.checkpoint_every={self.checkpoint_every!r} must be >= 1")
        if self.total_steps is None and self.epochs is None:
            raise ValueError("TrainConfig needs total_steps or epochs")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The config ``to_dict`` wrote, or one written when :data:`MOVED_TO_MODEL` were top-level fields too:
        those go into ``model``, whose own entry wins (as it did when the network was built then)."""
        data = dict(data)
        moved = {k: data.pop(k) for k in MOVED_TO_MODEL if k in data}
        if moved:
            data["model"] = {**moved, **(data.get("model") or {})}
        return cls(**data)

    def replace(self, **overrides: Any) -> TrainConfig:
        """A copy with ``overrides``; a policy setting (any family's) goes into ``model``."""
        valid = {f.name for f in dataclasses.fields(self)}
        network = {k: overrides.pop(k) for k in list(overrides) if k not in valid and k in _MODEL_FIELDS}
        unknown = sorted(set(overrides) - valid)
        if unknown:
            raise TypeError(
                f"unknown training setting(s) {unknown}; valid: {sorted(valid)} and the policies' settings"
            )
        if network:
            overrides["model"] = {**overrides.get("model", self.model), **network}
        return dataclasses.replace(self, **overrides)

    def policy_setting(self, name: str) -> Any:
        """The network setting ``name`` this config builds for its family (``policy``): its ``model`` entry, else
        the family's default, e.g. the image size to collect demos at. ``AttributeError`` when the family has
        no such setting. An agent's settings are ``agent.policy_config``, which also holds what the agent was
        given beside the preset and what the dataset decides."""
        cls = policy_config_class(self.policy)
        if name not in cls.field_names():
            raise AttributeError(f"{cls.__name__} (policy {self.policy!r}) has no setting {name!r}")
        return getattr(cls(**cls.own_values(self.model)), name)


PRESETS: dict[str, TrainConfig] = {
    # every number from the paper / the authors' configuration (GPU-sized)
    "paper": TrainConfig(
        num_demos=100,
        epochs=50,
        lr_schedule="cosine_restarts",
        checkpoint_every=None,  # every 5 epochs
        eval_episodes=100,
        model={"image_size": 128, "num_proposals": 20, "history": 10},
    ),
    # sized for a 2-core CPU so examples/bc_sorting.py finishes in 60 minutes (see the module docstring)
    "cpu": TrainConfig(
        num_demos=None,
        lr=1e-3,
        total_steps=4000,
        checkpoint_every=250,
        checkpoint_batches=16,
        lr_schedule="cosine",
        eval_horizon=600,
        eval_episodes=50,
        model={"image_size": 64, "num_proposals": 10, "history": 5, "proprio_norm": True},
    ),
    # smoke test: the whole pipeline in a few minutes; the success rate means nothing
    "quick": TrainConfig(
        num_demos=2,
        total_steps=6,
        checkpoint_every=3,
        checkpoint_batches=2,
        batch_size=4,
        log_every=1,
        eval_horizon=20,
        eval_episodes=2,
        model={
            "image_size": 32,
            "num_proposals": 4,
            "history": 3,
            "num_layers": 1,
            "mlp_dims": [64, 64],
            "rnn_hidden": 32,
            "rnn_layers": 1,
        },
    ),
}


def get_preset(name: str, *, task: str | None = None, **overrides: Any) -> TrainConfig:
    """The named preset with task-specific defaults (Kitchen's 0.1 grad clip) and ``overrides`` applied."""
    if isinstance(name, TrainConfig):
        config = name
    elif name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid: {sorted(PRESETS)}")
    else:
        config = PRESETS[name]
    if task in LONG_HORIZON_TASKS and "grad_clip" not in overrides:
        overrides["grad_clip"] = 0.1
    return config.replace(**overrides)
