"""Object proposals: images (N, 3, H, W) uint8 -> exactly K boxes (N, K, 4) XYXY pixels + scores (N, K).

Sources: the shipped sim-pretrained RPN (:func:`load_pretrained_rpn`), a torchvision detection checkpoint
(:func:`load_torchvision_checkpoint`) and ground-truth "oracle" boxes (:class:`OracleProposals`, analysis only).
:class:`ProposalModule` makes any of them a TensorDict module (``agentview_image`` -> ``proposals``,
``proposal_scores``).

Shipped weights (``weights/``): ``sim_rpn.pt`` is the default; earlier versions stay next to it (``sim_rpn_v3.pt``)
because datasets record the weights their proposals came from (``proposal_source = "sim_rpn:<digest>"``, see
:func:`weights_digest`) and a policy acts with the same weights (:func:`find_sim_rpn_weights`). Each ``.pt`` has a
JSON card: the command that made it, what it was trained on, and the proposal NMS IoU to use it with.
"""

from __future__ import annotations

from viola_rl.proposals.base import DEFAULT_K, ProposalModel, ProposalModule, ResizedProposals, filter_and_pad
from viola_rl.proposals.oracle import OracleProposals
from viola_rl.proposals.recall import recall_at_k, recall_counts
from viola_rl.proposals.rpn import (
    RPN_IMAGE_SIZE,
    SimRPN,
    find_sim_rpn_weights,
    load_pretrained_rpn,
    pretrained_proposals,
    weights_digest,
)
from viola_rl.proposals.torchvision_ckpt import TorchvisionRPNProposals, load_torchvision_checkpoint

__all__ = [
    "DEFAULT_K",
    "OracleProposals",
    "ProposalModel",
    "ProposalModule",
    "RPN_IMAGE_SIZE",
    "ResizedProposals",
    "SimRPN",
    "TorchvisionRPNProposals",
    "filter_and_pad",
    "find_sim_rpn_weights",
    "load_pretrained_rpn",
    "load_torchvision_checkpoint",
    "pretrained_proposals",
    "recall_at_k",
    "weights_digest",
    "recall_counts",
]
