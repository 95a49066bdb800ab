"""VIOLA's object-centric encoder (per-step tokens + temporal transformer) and the BC / BC-RNN observation nets."""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from viola_rl import hardware
from viola_rl.fusion import InferenceCopy
from viola_rl.keys import OBS_KEYS, PROPOSALS
from viola_rl.modules.temporal import TemporalCode
from viola_rl.modules.tokens import KeypointToken, RegionTokens
from viola_rl.modules.transformer import TemporalTransformer
from viola_rl.modules.trunks import ResNet18Trunk, SpatialSoftmax

if TYPE_CHECKING:
    from viola_rl.modules.config import ImageProprioConfig, ObjectCentricConfig

__all__ = [
    "ObjectCentricEncoder",
    "ViolaEncoderNet",
    "ImageProprioNet",
    "ProprioNorm",
    "grid_boxes",
    "missing_proposals",
    "set_cnn_autocast",
    "OBS_KEYS",
]

AGENTVIEW, EYE, JOINT, GRIPPER = OBS_KEYS
TOKENS_KEY = ("viola", "tokens")
EMBEDDING_KEY = ("viola", "embedding")


def missing_proposals(
    who: str, td: TensorDictBase, how: str = "ProposalTransform(agent.get_proposal_module(), K)"
) -> str:
    """The message of the ``KeyError`` a VIOLA network raises when its input has no ``proposals``: networks
    never propose boxes themselves, the env does (``how``: the transform to add)."""
    return (
        f"{who}: the input has no `proposals` (..., K, 4), which a VIOLA policy reads: add a "
        f"viola_rl.envs.{how} to the env (or pass `proposals` with the observations); the input has "
        f"{sorted(map(str, td.keys()))}"
    )


def grid_boxes(image_size: int, grid: int) -> torch.Tensor:
    """A regular ``grid x grid`` tiling of the image as XYXY pixel boxes, row-major: (grid * grid, 4)."""
    edges = torch.linspace(0.0, float(image_size), grid + 1)
    y1, x1 = torch.meshgrid(edges[:-1], edges[:-1], indexing="ij")
    y2, x2 = torch.meshgrid(edges[1:], edges[1:], indexing="ij")
    return torch.stack([x1, y1, x2, y2], dim=-1).reshape(-1, 4)


class ProprioNorm(nn.Module):
    """Standardises joint and gripper positions, ``(x - mean) / std``, with statistics of the training demos.

    The statistics are buffers, so they travel in the policy's state dict (and so in every checkpoint); until
    :meth:`set_stats` is called it is the identity. Why: the gripper fingers move ~0.02 m between open and
    closed, a signal a fresh ``Linear`` barely sees next to LayerNorm-ed image tokens, so an un-normalised
    policy confuses the gripper's mode for thousands of steps (robomimic and LeRobot normalise observations
    for the same reason; the paper did not, and the ``paper`` preset keeps that).
    """

    def __init__(self, joint_dim: int, gripper_dim: int) -> None:
        super().__init__()
        self.register_buffer("joint_mean", torch.zeros(joint_dim))
        self.register_buffer("joint_std", torch.ones(joint_dim))
        self.register_buffer("gripper_mean", torch.zeros(gripper_dim))
        self.register_buffer("gripper_std", torch.ones(gripper_dim))

    @torch.no_grad()
    def set_stats(self, stats: dict[str, torch.Tensor], min_std: float = 1e-3) -> None:
        """``stats``: ``{"joint_mean", "joint_std", "gripper_mean", "gripper_std"}`` (std floored at ``min_std``)."""
        for name, buf in self.named_buffers():
            if name not in stats:
                raise KeyError(f"ProprioNorm.set_stats needs {name!r}; got {sorted(stats)}")
            value = torch.as_tensor(stats[name], dtype=buf.dtype).reshape(-1)
            if value.shape != buf.shape:
                raise ValueError(
                    f"ProprioNorm {name}: expected shape {tuple(buf.shape)}, got {tuple(value.shape)}"
                )
            buf.copy_(value.clamp_min(min_std) if name.endswith("std") else value)

    def forward(self, joint: torch.Tensor, gripper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        joint = (joint.float() - self.joint_mean) / self.joint_std
        gripper = (gripper.float() - self.gripper_mean) / self.gripper_std
        return joint, gripper


class _CnnRunner(nn.Module):
    """Runs a trunk on uint8 (or [0, 1] float) images, channels-last when enabled, under autocast when the
    precision calls for it.

    ``autocast``: True = bf16 autocast on every device, False = never, None = decided per device from its
    hardware (:func:`viola_rl.hardware.autocast_dtype` with ``"auto"``: bf16 on a CPU with AMX / AVX-512-bf16,
    fp32 on other CPUs, bf16 or fp16 on CUDA). The decision is made on the first forward on a device and kept
    (a plain dict, outside the state dict; setting ``autocast`` or copying / pickling the module clears it), so
    it costs nothing per step and is never written into a checkpoint.
    """

    def __init__(self, trunk: nn.Module, image_size: int, channels_last: bool, autocast: bool | None) -> None:
        super().__init__()
        self.trunk, self.image_size = trunk, image_size
        self.channels_last = channels_last
        self._dtypes: dict[str, torch.dtype | None] = {}
        self.autocast = autocast
        if channels_last:
            self.trunk.to(memory_format=torch.channels_last)
        # acting in fp32 (eval mode, no gradients) runs a copy with BatchNorm folded into the convs: the same
        # features up to float rounding. Not under autocast: there the folded weights round differently, so
        # acting would no longer compute what training and validation compute
        self._inference = InferenceCopy(channels_last)

    @property
    def autocast(self) -> bool | None:
        return self._autocast

    @autocast.setter
    def autocast(self, value: bool | None) -> None:
        if value is not None and not isinstance(value, bool):
            raise TypeError(f"autocast must be True, False or None (decide from the hardware), got {value!r}")
        self._autocast = value
        self._dtypes = {}

    def autocast_dtype(self, device: torch.device) -> torch.dtype | None:
        """The autocast dtype this trunk runs under on ``device`` (None: fp32), decided once per device."""
        key = str(device)
        if key not in self._dtypes:
            precision = "auto" if self._autocast is None else ("bf16" if self._autocast else "fp32")
            self._dtypes[key] = hardware.autocast_dtype(device, precision)
        return self._dtypes[key]

    def __getstate__(self) -> dict:  # a copy or another process decides again, on its own hardware
        state = super().__getstate__()
        return {**state, "_dtypes": {}}

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.shape[-3:] != (3, self.image_size, self.image_size):
            raise ValueError(
                f"expected images (..., 3, {self.image_size}, {self.image_size}) (CHW), got "
                f"{tuple(images.shape)}; set the policy config's image_size to the dataset's image size"
            )
        lead = images.shape[:-3]
        x = images.reshape(-1, *images.shape[-3:])
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        dtype = self.autocast_dtype(x.device)
        ctx = (
            torch.autocast(device_type=x.device.type, dtype=dtype)
            if dtype is not None
            else contextlib.nullcontext()
        )
        folded = dtype is None and not self.training and not torch.is_grad_enabled()
        trunk = self._inference(self.trunk) if folded else self.trunk
        with ctx:
            feat = trunk(x)
        # keep the trunk's memory format: a contiguous (NCHW) gradient arriving at a channels_last bf16 conv
        # makes its backward take a slow path on CPU
        return feat.float().reshape(*lead, *feat.shape[1:])


def set_cnn_autocast(module: nn.Module, autocast: bool | None) -> int:
    """Set the precision of every CNN trunk inside ``module``: True = bf16 autocast, False = fp32, None =
    decided from the hardware (see :class:`_CnnRunner`). Returns how many trunks were set. Acting only: the
    module's policy config (and so what a checkpoint records) is left as it is."""
    runners = [m for m in module.modules() if isinstance(m, _CnnRunner)]
    for runner in runners:
        runner.autocast = autocast
    return len(runners)


class ViolaEncoderNet(nn.Module):
    """Plain-tensor core of :class:`ObjectCentricEncoder` (same shapes, see there).

    ``encode(agentview, eye, joint, gripper, proposals)`` -> tokens (*lead, N_tok, D) (no temporal code);
    ``aggregate(tokens (B, T, N_tok, D), mask=None)`` -> (B, T, D) action-token outputs;
    ``forward(...)`` -> (tokens, embedding).
    """

    def __init__(self, config: ObjectCentricConfig, fixed_boxes: torch.Tensor | None = None) -> None:
        super().__init__()
        c, d = config, config.embed_dim
        if fixed_boxes is None and not isinstance(getattr(c, "num_proposals", None), int):
            raise ValueError(
                f"{type(c).__name__} has no num_proposals: an encoder over proposals needs a VIOLAConfig "
                "(or fixed_boxes, as VIOLA-Patch's grid)"
            )
        self.config = c
        self.workspace = _CnnRunner(ResNet18Trunk("layer2"), c.image_size, c.channels_last, c.cnn_autocast)
        self.eye = _CnnRunner(ResNet18Trunk("layer2"), c.image_size, c.channels_last, c.cnn_autocast)
        self.global_token = KeypointToken(128, c.global_keypoints, d)
        self.eye_token = KeypointToken(128, c.eye_keypoints, d)
        self.has_regions = c.region_visual or c.region_position
        if self.has_regions:
            self.regions = RegionTokens(
                128, d, c.image_size, roi_size=c.roi_size, box_noise=c.box_noise, visual=c.region_visual,
                position=c.region_position, roi_impl=c.roi_impl, feat_stride=8,
            )  # fmt: skip
        self.proprio_norm = ProprioNorm(c.joint_dim, c.gripper_dim) if c.proprio_norm else None
        self.joint_token = nn.Linear(c.joint_dim, d)
        self.gripper_token = nn.Linear(c.gripper_dim, d)
        init = torch.zeros(d) if c.action_token_init == "zeros" else torch.randn(d)
        self.action_token = nn.Parameter(init)
        self.temporal = TemporalCode(d) if c.temporal_code else None
        self.transformer = TemporalTransformer(
            d,
            c.num_layers,
            c.num_heads,
            c.head_dim,
            c.ff_dim,
            c.dropout,
            c.drop_path,
            causal=c.temporal_window,
        )
        self.register_buffer("fixed_boxes", fixed_boxes, persistent=False)
        self.num_boxes = c.num_proposals if fixed_boxes is None else fixed_boxes.shape[0]
        self.tokens_per_step = 5 + (self.num_boxes if self.has_regions else 0)

    def encode(
        self,
        agentview: torch.Tensor,
        eye: torch.Tensor,
        joint: torch.Tensor,
        gripper: torch.Tensor,
        proposals: torch.Tensor | None = None,
    ) -> torch.Tensor:
        lead = agentview.shape[:-3]
        feat = self.workspace(agentview)
        feat = feat.reshape(-1, *feat.shape[-3:])
        n = feat.shape[0]
        parts = [self.action_token.expand(n, 1, -1), self.global_token(feat)[:, None]]
        if self.has_regions:
            parts.append(self.regions(feat, self._boxes(proposals, lead, n)))
        eye_feat = self.eye(eye)
        parts.append(self.eye_token(eye_feat.reshape(n, *eye_feat.shape[-3:]))[:, None])
        if self.proprio_norm is not None:
            joint, gripper = self.proprio_norm(joint, gripper)
        parts.append(self.joint_token(joint.float().reshape(n, -1))[:, None])
        parts.append(self.gripper_token(gripper.float().reshape(n, -1))[:, None])
        return torch.cat(parts, dim=1).reshape(*lead, self.tokens_per_step, -1)

    def _boxes(self, proposals: torch.Tensor | None, lead: torch.Size, n: int) -> torch.Tensor:
        if self.fixed_boxes is not None:
            return self.fixed_boxes.expand(n, -1, -1)
        if proposals is None:
            raise KeyError(
                "the encoder needs `proposals` (..., K, 4): add a viola_rl.envs.ProposalTransform to the env "
                "(or pass `proposals` with the observations)"
            )
        if proposals.shape != (*lead, self.num_boxes, 4):
            raise ValueError(
                f"proposals must be {(*lead, self.num_boxes, 4)} (K = VIOLAConfig.num_proposals = "
                f"{self.num_boxes}), got {tuple(proposals.shape)}"
            )
        return proposals.reshape(n, self.num_boxes, 4)

    def aggregate(self, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        if self.temporal is not None:
            tokens = self.temporal(tokens)
        return self.transformer(tokens, mask)[:, :, 0]

    def forward(
        self,
        agentview: torch.Tensor,
        eye: torch.Tensor,
        joint: torch.Tensor,
        gripper: torch.Tensor,
        proposals: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        tokens = self.encode(agentview, eye, joint, gripper, proposals)
        return tokens, self.aggregate(tokens, mask)


class ObjectCentricEncoder(TensorDictModuleBase):
    """VIOLA's encoder as a TensorDictModule.

    Reads (B, T, ...) entries: ``agentview_image`` and ``robot0_eye_in_hand_image`` (B, T, 3, H, W) uint8
    (scaled to [0, 1] here; float input is taken as already scaled), ``robot0_joint_pos`` (B, T, 7),
    ``robot0_gripper_qpos`` (B, T, 2), ``proposals`` (B, T, K, 4) float XYXY pixels (not read by the Patch
    variant, which uses fixed grid boxes), and optionally ``mask`` (B, T) bool (False = padding at an episode
    start; real steps never attend to padded steps).

    Writes ``("viola", "tokens")`` (B, T, N_tok, D): the per-step tokens
    ``[action, global, K regions, eye-in-hand, joint, gripper]`` (N_tok = K + 5; 5 without region tokens),
    WITHOUT the temporal code (that is added inside :meth:`aggregate`, by window index), and
    ``("viola", "embedding")`` (B, T, D): the transformer output at each step's action token (step t sees
    steps <= t only, or step t only with ``temporal_window=False``).

    Closed loop: ``encode_frames(obs_td)`` runs the CNNs on new frames only (any batch dims) and returns
    their tokens; keep the last ``history`` of them and call ``aggregate(tokens_window (B, T, N, D), mask)``
    for the embedding of the newest step (B, D). The encoder never proposes boxes itself: ``proposals`` comes
    with the observations (a :class:`~viola_rl.proposals.transform.ProposalTransform` on the env, or the
    dataset's ``obs/proposals``); without it a VIOLA encoder raises ``KeyError``.
    ``image_size`` sets the ResNet map (image_size / 8) and so the ROI scale (1/8).
    To freeze it: ``encoder.requires_grad_(False).eval()``.

    To use it inside other agents from raw env observations (a frame-history transform,
    :class:`~viola_rl.modules.compose.EncoderEmbedding`, :func:`~viola_rl.modules.compose.load_encoder` from a
    VIOLA checkpoint), see :mod:`viola_rl.modules.compose` and ``docs/compose_encoder.md``.
    """

    def __init__(
        self,
        config: ObjectCentricConfig,
        *,
        fixed_boxes: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.net = ViolaEncoderNet(config, fixed_boxes=fixed_boxes)
        self.uses_proposals = fixed_boxes is None and self.net.has_regions
        self.in_keys = list(OBS_KEYS) + ([PROPOSALS] if self.uses_proposals else [])
        self.out_keys = [TOKENS_KEY, EMBEDDING_KEY]

    def _proposals(self, td: TensorDictBase) -> torch.Tensor | None:
        if not self.uses_proposals:
            return None
        if PROPOSALS not in td.keys():
            raise KeyError(missing_proposals("ObjectCentricEncoder", td))
        return td.get(PROPOSALS)

    def encode_frames(self, obs_td: TensorDictBase) -> torch.Tensor:
        """Tokens (*batch, N_tok, D) of the frames in ``obs_td`` (no temporal code)."""
        return self.net.encode(
            obs_td.get(AGENTVIEW),
            obs_td.get(EYE),
            obs_td.get(JOINT),
            obs_td.get(GRIPPER),
            self._proposals(obs_td),
        )

    def aggregate(self, tokens_window: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Embedding (B, D) of the LAST step of a (B, T, N_tok, D) window of cached tokens."""
        return self.net.aggregate(tokens_window, mask)[:, -1]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tokens = self.encode_frames(tensordict)
        tensordict.set(TOKENS_KEY, tokens)
        tensordict.set(EMBEDDING_KEY, self.net.aggregate(tokens, tensordict.get("mask", None)))
        return tensordict


class ImageProprioNet(nn.Module):
    """robomimic-style per-step observation encoder for the BC / BC-RNN baselines.

    Per camera: ResNet18Conv (torchvision ResNet-18 to ``layer4``, random init) -> SpatialSoftmax (32 keypoints)
    -> Linear(64, 64); concatenated with joint and gripper positions. (*lead, ...) -> (*lead, 128 + 7 + 2).
    """

    def __init__(self, config: ImageProprioConfig) -> None:
        super().__init__()
        c = config
        self.cnns = nn.ModuleList(
            [
                _CnnRunner(ResNet18Trunk(c.bc_trunk_depth), c.image_size, c.channels_last, c.cnn_autocast)
                for _ in range(2)
            ]
        )
        ch = self.cnns[0].trunk.out_channels
        self.keypoints = nn.ModuleList([SpatialSoftmax(ch, c.bc_keypoints) for _ in range(2)])
        self.proj = nn.ModuleList([nn.Linear(2 * c.bc_keypoints, c.bc_feature_dim) for _ in range(2)])
        self.out_dim = 2 * c.bc_feature_dim + c.joint_dim + c.gripper_dim
        self.proprio_norm = ProprioNorm(c.joint_dim, c.gripper_dim) if c.proprio_norm else None

    def forward(
        self, agentview: torch.Tensor, eye: torch.Tensor, joint: torch.Tensor, gripper: torch.Tensor
    ) -> torch.Tensor:
        lead = agentview.shape[:-3]
        feats = []
        for img, cnn, kp, proj in zip((agentview, eye), self.cnns, self.keypoints, self.proj):
            f = cnn(img)
            feats.append(proj(kp(f.reshape(-1, *f.shape[-3:]))))
        n = feats[0].shape[0]
        if self.proprio_norm is not None:
            joint, gripper = self.proprio_norm(joint, gripper)
        feats += [joint.float().reshape(n, -1), gripper.float().reshape(n, -1)]
        return torch.cat(feats, dim=-1).reshape(*lead, self.out_dim)
