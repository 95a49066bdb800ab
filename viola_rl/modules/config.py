"""The policies' configurations: one class per policy family, each holding only the settings its network reads.

As in LeRobot's policy folders (``ACTConfig``, ``DiffusionConfig``, registered by a type name), each family's
config class sits beside its builder (``viola_rl/modules/policies/<family>.py``) and is registered under the
family's name (:data:`POLICY_CONFIGS`: ``"viola"`` -> ``VIOLAConfig``, ``"patch"`` -> ``VIOLAPatchConfig``,
``"bc"`` -> ``BCConfig``, ``"bc_rnn"`` -> ``BCRNNConfig``). This module holds what they share:

* :class:`PolicyConfig`, the common base (image size, action / proprio sizes, history, GMM head, precision and
  layout switches, proprio normalisation), never built itself;
* :class:`ObjectCentricConfig`, the object-centric encoder's settings (VIOLA and VIOLA-Patch: tokens,
  transformer, RoI pooling, the ablation switches, random erasing);
* :class:`ImageProprioConfig`, the robomimic observation net's settings (BC and BC-RNN);
* the registry and the dict form a model file stores (:meth:`PolicyConfig.to_dict`: the fields and ``"type"``),
  with :func:`policy_config_from_dict`, which also reads the one dict of every family's fields that model files
  of format 1 hold.

Plain values only, so a checkpoint stores a config as a dict. Every field is checked when the config is built,
with a one-line error naming the class and the field; a field the family does not have is refused by
:meth:`PolicyConfig.check_fields` (naming the family that has it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

__all__ = [
    "POLICY_CONFIGS",
    "ImageProprioConfig",
    "ObjectCentricConfig",
    "PolicyConfig",
    "all_policy_fields",
    "check_known_fields",
    "policy_config_class",
    "policy_config_from_dict",
    "register_policy_config",
]

#: policy type name -> its config class (filled by :func:`register_policy_config` as
#: ``viola_rl.modules.policies`` is imported, which ``viola_rl.modules`` does first)
POLICY_CONFIGS: dict[str, type[PolicyConfig]] = {}


def check_positive(config: Any, names: Iterable[str]) -> None:
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"{type(config).__name__}.{name} must be a positive int, got {value!r}")


def check_choices(config: Any, choices: Mapping[str, tuple[Any, ...]]) -> None:
    for name, allowed in choices.items():
        if getattr(config, name) not in allowed:
            raise ValueError(
                f"{type(config).__name__}.{name} must be one of {allowed}, got {getattr(config, name)!r}"
            )


def check_sizes(config: Any, name: str) -> None:
    value = tuple(getattr(config, name))
    if any((not isinstance(h, int)) or isinstance(h, bool) or h <= 0 for h in value):
        raise ValueError(f"{type(config).__name__}.{name} must be positive ints, got {value!r}")
    setattr(config, name, value)


@dataclass
class PolicyConfig:
    """What every policy family reads; defaults are the paper's (docs/model.md). The base of the family
    configs (:data:`POLICY_CONFIGS`), not a config of its own: build ``VIOLAConfig``, ``BCConfig``, ..."""

    #: the registered type name (``"viola"``, ``"patch"``, ``"bc"``, ``"bc_rnn"``), set by the registry
    policy_type: ClassVar[str] = ""
    #: what a family without the setting acts as: it reads no proposals (K = None) and trains without random
    #: erasing. Plain class attributes, not fields: :class:`VIOLAConfig` / :class:`ObjectCentricConfig`
    #: declare the fields
    num_proposals = None
    random_erasing = False

    image_size: int = 128
    """Square image size in pixels; the VIOLA feature map is image_size / 8."""
    action_dim: int = 7
    joint_dim: int = 7
    gripper_dim: int = 2
    history: int = 10
    """Steps per training window (H + 1; VIOLA's attention window); BC-RNN's chunks default to it."""
    num_modes: int = 5
    min_std: float = 1e-4
    channels_last: bool = True
    """Store conv weights and images channels-last (the fast convolution layout on CPU, fp32 or bf16)."""
    cnn_autocast: bool | None = None
    """Precision of the CNN trunks. None (default): decided at run time from the hardware of the device the
    trunks run on (:func:`viola_rl.hardware.autocast_dtype`: bf16 on CPUs with AMX / AVX-512-bf16 and on
    CUDA, fp32 on other CPUs, where bf16 is emulated and slower). True: always bf16 autocast; False: fp32."""
    proprio_norm: bool = False
    """Standardise joint/gripper positions with the training demos' statistics (:class:`ProprioNorm`);
    the paper did not normalise observations."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not self.policy_type:
            raise TypeError(
                f"{name} is the common base of the policy configs, not one itself; build a family's config: "
                + ", ".join(f"{c.__name__} ({t!r})" for t, c in sorted(POLICY_CONFIGS.items()))
            )
        check_positive(self, "image_size action_dim joint_dim gripper_dim history num_modes".split())
        if self.image_size % 8 != 0:
            raise ValueError(f"{name}.image_size must be divisible by 8, got {self.image_size!r}")
        if not self.min_std > 0:
            raise ValueError(f"{name}.min_std must be > 0, got {self.min_std!r}")
        if self.cnn_autocast is not None and not isinstance(self.cnn_autocast, bool):
            raise ValueError(
                f"{name}.cnn_autocast must be True, False or None (hardware), got {self.cnn_autocast!r}"
            )

    # ------------------------------------------------------------------ fields of the family
    @classmethod
    def field_names(cls) -> frozenset[str]:
        """The settings this family has (its dataclass fields)."""
        return frozenset(f.name for f in dataclasses.fields(cls))

    @classmethod
    def check_fields(cls, names: Iterable[str], where: str = "") -> None:
        """Refuse settings this family does not have (``TypeError``, one line naming the family, the field and
        the family classes that do have it). ``where`` says where they were given (``"model="``, ``"--set"``)."""
        unknown = sorted(set(names) - cls.field_names())
        if not unknown:
            return
        owners = {
            n: sorted(c.__name__ for c in POLICY_CONFIGS.values() if n in c.field_names()) for n in unknown
        }
        said = "; ".join(
            f"{n!r} is a setting of {', '.join(o)}" if o else f"{n!r} is no policy's setting"
            for n, o in owners.items()
        )
        raise TypeError(
            f"{cls.__name__} (policy {cls.policy_type!r}) has no setting {', '.join(map(repr, unknown))}"
            f"{f' (given in {where})' if where else ''}: {said}; its settings: {sorted(cls.field_names())}"
        )

    @classmethod
    def own_values(cls, values: Mapping[str, Any]) -> dict[str, Any]:
        """The entries of ``values`` this family has: a preset's ``model`` dict is shared by every family."""
        mine = cls.field_names()
        return {k: v for k, v in values.items() if k in mine}

    # ------------------------------------------------------------------ stored form
    def to_dict(self) -> dict[str, Any]:
        """The config as model files and trainer checkpoints store it: its fields (tuples as lists) and
        ``"type"`` (the registered name, which :func:`policy_config_from_dict` builds the class of)."""
        d = dataclasses.asdict(self)
        return {"type": self.policy_type, **{k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}}


@dataclass
class ObjectCentricConfig(PolicyConfig):
    """The object-centric encoder's settings, shared by VIOLA and VIOLA-Patch (docs/model.md)."""

    embed_dim: int = 64
    num_layers: int = 4
    num_heads: int = 6
    head_dim: int = 64
    ff_dim: int = 256
    dropout: float = 0.1
    drop_path: float = 0.1
    global_keypoints: int = 32
    eye_keypoints: int = 16
    roi_size: int = 6
    box_noise: float = 1.0
    """Uniform +-pixels of box noise in training mode."""
    action_token_init: Literal["normal", "zeros"] = "normal"
    mlp_dims: tuple[int, ...] = (1024, 1024)
    roi_impl: Literal["grid_sample", "torchvision"] = "grid_sample"
    # ablation switches (docs/model.md); all True = VIOLA
    temporal_window: bool = True
    """False: each step attends to its own tokens only (transformer on the current step)."""
    temporal_code: bool = True
    region_visual: bool = True
    region_position: bool = True
    random_erasing: bool = True
    """Random erasing on both images in training: the trainer applies what this records (BC and BC-RNN have
    no such setting: they train without it, as the paper's baselines did)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        name = type(self).__name__
        check_positive(
            self,
            "embed_dim num_layers num_heads head_dim ff_dim global_keypoints eye_keypoints roi_size".split(),
        )
        if self.embed_dim % 8 != 0:
            raise ValueError(f"{name}.embed_dim must be divisible by 8 (box code), got {self.embed_dim!r}")
        for field in ("dropout", "drop_path"):
            if not 0.0 <= getattr(self, field) < 1.0:
                raise ValueError(f"{name}.{field} must be in [0, 1), got {getattr(self, field)!r}")
        if self.box_noise < 0:
            raise ValueError(f"{name}.box_noise must be >= 0, got {self.box_noise!r}")
        check_choices(
            self, {"action_token_init": ("normal", "zeros"), "roi_impl": ("grid_sample", "torchvision")}
        )
        check_sizes(self, "mlp_dims")


@dataclass
class ImageProprioConfig(PolicyConfig):
    """robomimic's per-step observation net (:class:`~viola_rl.modules.encoder.ImageProprioNet`), shared by
    BC and BC-RNN: ResNet-18 to ``bc_trunk_depth``, ``bc_keypoints`` spatial-softmax keypoints, a
    ``bc_feature_dim`` projection per camera."""

    bc_trunk_depth: Literal["layer2", "layer4"] = "layer4"
    bc_keypoints: int = 32
    bc_feature_dim: int = 64

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, ("bc_keypoints", "bc_feature_dim"))
        check_choices(self, {"bc_trunk_depth": ("layer2", "layer4")})


# ---------------------------------------------------------------------------- registry
def register_policy_config(name: str):
    """Class decorator: register a family's config class under the policy type ``name``."""

    def register(cls: type[PolicyConfig]) -> type[PolicyConfig]:
        if name in POLICY_CONFIGS and POLICY_CONFIGS[name] is not cls:
            raise ValueError(f"policy type {name!r} is registered already ({POLICY_CONFIGS[name].__name__})")
        cls.policy_type = name
        POLICY_CONFIGS[name] = cls
        return cls

    return register


def _registry() -> dict[str, type[PolicyConfig]]:
    # filled when viola_rl.modules.policies is imported, which importing this module (its package's
    # __init__) has done before any of these functions can run
    return POLICY_CONFIGS


def policy_config_class(name: str) -> type[PolicyConfig]:
    """The config class of the policy type ``name``; ``ValueError`` naming the valid ones."""
    configs = _registry()
    if name not in configs:
        raise ValueError(f"unknown policy type {name!r}; valid: {sorted(configs)}")
    return configs[name]


def all_policy_fields() -> frozenset[str]:
    """Every setting any family has (what a preset's shared ``model`` dict may hold)."""
    return frozenset().union(*(c.field_names() for c in _registry().values()))


def check_known_fields(names: Iterable[str], where: str = "TrainConfig.model") -> None:
    """Refuse names no family has (``TypeError``, one line with the valid ones)."""
    unknown = sorted(set(names) - all_policy_fields())
    if unknown:
        raise TypeError(
            f"{where} has unknown policy setting(s) {unknown}; the families' settings: "
            f"{sorted(all_policy_fields())}"
        )


def policy_config_from_dict(data: Mapping[str, Any], family: str | None = None) -> PolicyConfig:
    """The config a model file or trainer checkpoint stored: ``data["type"]`` names the class (format 2,
    :meth:`PolicyConfig.to_dict`). Without it (model files of format 1, where one dict held every family's
    fields) ``family`` does (the run's ``train_config["policy"]``, ``"viola"`` when that is missing too), and
    the other families' fields are dropped. A field no family has is refused (``TypeError``).
    """
    data = dict(data)
    kind = data.pop("type", None) or family or "viola"
    cls = policy_config_class(kind)
    check_known_fields(data)
    return cls(**cls.own_values(data))
