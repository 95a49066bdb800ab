"""``PolicyConfig``: the sizes and switches of every policy (VIOLA, VIOLA-Patch, BC, BC-RNN) and of the
object-centric encoder. Plain values only, so a checkpoint stores it as a dict (``dataclasses.asdict``).
It is the one home of the network's settings (image size, K, history, ...): a training preset
(``viola_rl.agents.presets``) sets them in its ``model`` dict.

It has a module of its own so that the encoder and the policy builders both import it, and neither imports
the other's module for it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["PolicyConfig"]


@dataclass
class PolicyConfig:
    """Sizes and switches of every policy here; defaults are the paper's (docs/model.md)."""

    image_size: int = 128
    """Square image size in pixels; the VIOLA feature map is image_size / 8."""
    action_dim: int = 7
    joint_dim: int = 7
    gripper_dim: int = 2
    num_proposals: int = 20
    """K region proposals per step."""
    embed_dim: int = 64
    num_layers: int = 4
    num_heads: int = 6
    head_dim: int = 64
    ff_dim: int = 256
    dropout: float = 0.1
    drop_path: float = 0.1
    history: int = 10
    """Steps per window (H + 1)."""
    global_keypoints: int = 32
    eye_keypoints: int = 16
    roi_size: int = 6
    box_noise: float = 1.0
    """Uniform +-pixels of box noise in training mode."""
    action_token_init: Literal["normal", "zeros"] = "normal"
    mlp_dims: tuple[int, ...] = (1024, 1024)
    num_modes: int = 5
    min_std: float = 1e-4
    roi_impl: Literal["grid_sample", "torchvision"] = "grid_sample"
    channels_last: bool = True
    """Store conv weights and images channels-last (the fast convolution layout on CPU, fp32 or bf16)."""
    cnn_autocast: bool | None = None
    """Precision of the CNN trunks. None (default): decided at run time from the hardware of the device the
    trunks run on (:func:`viola_rl.hardware.autocast_dtype`: bf16 on CPUs with AMX / AVX-512-bf16 and on
    CUDA, fp32 on other CPUs, where bf16 is emulated and slower). True: always bf16 autocast; False: fp32."""
    # ablation switches (docs/model.md); all True = VIOLA
    temporal_window: bool = True
    """False: each step attends to its own tokens only (transformer on the current step)."""
    temporal_code: bool = True
    region_visual: bool = True
    region_position: bool = True
    random_erasing: bool = True
    """Random erasing on both images in training: the trainer applies what this records (an agent's
    config has it off for BC / BC-RNN, as the paper trained them; :func:`viola_rl.agents.settings.make_policy_config`)."""
    proprio_norm: bool = False
    """Standardise joint/gripper positions with the training demos' statistics (:class:`ProprioNorm`);
    the paper did not normalise observations."""
    # VIOLA-Patch
    patch_grid: int = 4
    # BC / BC-RNN (robomimic)
    bc_trunk_depth: Literal["layer2", "layer4"] = "layer4"
    bc_keypoints: int = 32
    bc_feature_dim: int = 64
    rnn_hidden: int = 1000
    rnn_layers: int = 2
    rnn_horizon: int = 10

    def __post_init__(self) -> None:
        positive = (
            "image_size action_dim joint_dim gripper_dim num_proposals embed_dim num_layers num_heads head_dim "
            "ff_dim history global_keypoints eye_keypoints roi_size num_modes patch_grid bc_keypoints "
            "bc_feature_dim rnn_hidden rnn_layers rnn_horizon"
        ).split()
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"PolicyConfig.{name} must be a positive int, got {value!r}")
        if self.image_size % 8 != 0:
            raise ValueError(f"PolicyConfig.image_size must be divisible by 8, got {self.image_size!r}")
        if self.embed_dim % 8 != 0:
            raise ValueError(
                f"PolicyConfig.embed_dim must be divisible by 8 (box code), got {self.embed_dim!r}"
            )
        for name in ("dropout", "drop_path"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"PolicyConfig.{name} must be in [0, 1), got {getattr(self, name)!r}")
        if self.box_noise < 0 or self.min_std <= 0:
            raise ValueError(f"need box_noise >= 0 and min_std > 0, got {self.box_noise!r}, {self.min_std!r}")
        choices = {
            "action_token_init": ("normal", "zeros"),
            "roi_impl": ("grid_sample", "torchvision"),
            "bc_trunk_depth": ("layer2", "layer4"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"PolicyConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.cnn_autocast is not None and not isinstance(self.cnn_autocast, bool):
            raise ValueError(
                f"PolicyConfig.cnn_autocast must be True, False or None (hardware), got {self.cnn_autocast!r}"
            )
        self.mlp_dims = tuple(self.mlp_dims)
        if any((not isinstance(h, int)) or h <= 0 for h in self.mlp_dims):
            raise ValueError(f"PolicyConfig.mlp_dims must be positive ints, got {self.mlp_dims!r}")
