"""Networks of viola_rl: VIOLA's object-centric encoder, its parts, the GMM head, and each policy family as
configuration + builder (:mod:`viola_rl.modules.policies`, settings shared by the families in
:mod:`viola_rl.modules.config`)."""

from __future__ import annotations

from viola_rl.modules.actor_critic import (
    BCPolicy,
    IBRLPolicy,
    IBRLSelector,
    QNet,
    RLActorNet,
    SteeredGMMActorNet,
    WindowPolicy,
    make_bc_proposal,
    make_critic,
    make_rl_actor,
)
from viola_rl.modules.config import (
    POLICY_CONFIGS,
    ImageProprioConfig,
    ObjectCentricConfig,
    PolicyConfig,
    policy_config_class,
    policy_config_from_dict,
)
from viola_rl.modules.encoder import (
    ImageProprioNet,
    ObjectCentricEncoder,
    ProprioNorm,
    ViolaEncoderNet,
    grid_boxes,
)
from viola_rl.modules.gmm import GMM, GMMHead
from viola_rl.modules.policies import (
    BCConfig,
    BCRNNConfig,
    BCRNNNet,
    BCRNNStepper,
    VIOLAConfig,
    VIOLAPatchConfig,
    find_module,
    make_actor,
    make_bc_actor,
    make_bc_rnn_actor,
    make_patch_actor,
    make_viola_actor,
)
from viola_rl.modules.roi import RoIAlign, roi_align_grid_sample
from viola_rl.modules.temporal import TemporalCode, sinusoidal_code
from viola_rl.modules.tokens import BoxPositionCode, KeypointToken, RegionTokens, box_position_code
from viola_rl.modules.transformer import DropPath, TemporalTransformer, block_causal_mask
from viola_rl.modules.trunks import ResNet18Trunk, SpatialSoftmax

__all__ = [
    "make_rl_actor",
    "make_critic",
    "make_bc_proposal",
    "RLActorNet",
    "SteeredGMMActorNet",
    "QNet",
    "IBRLSelector",
    "IBRLPolicy",
    "BCPolicy",
    "WindowPolicy",
    "BCConfig",
    "BCRNNConfig",
    "BCRNNNet",
    "BCRNNStepper",
    "BoxPositionCode",
    "DropPath",
    "GMM",
    "GMMHead",
    "ImageProprioNet",
    "ProprioNorm",
    "KeypointToken",
    "ObjectCentricEncoder",
    "ImageProprioConfig",
    "ObjectCentricConfig",
    "POLICY_CONFIGS",
    "PolicyConfig",
    "VIOLAConfig",
    "VIOLAPatchConfig",
    "make_actor",
    "policy_config_class",
    "policy_config_from_dict",
    "RegionTokens",
    "ResNet18Trunk",
    "RoIAlign",
    "SpatialSoftmax",
    "TemporalCode",
    "TemporalTransformer",
    "ViolaEncoderNet",
    "block_causal_mask",
    "box_position_code",
    "find_module",
    "grid_boxes",
    "make_bc_actor",
    "make_bc_rnn_actor",
    "make_patch_actor",
    "make_viola_actor",
    "roi_align_grid_sample",
    "sinusoidal_code",
]
