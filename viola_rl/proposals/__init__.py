"""Object proposals: images (N, 3, H, W) uint8 -> exactly K boxes (N, K, 4) XYXY pixels + scores (N, K).

Sources: the shipped sim-pretrained RPN (:func:`load_pretrained_rpn`), a torchvision detection checkpoint
(:func:`load_torchvision_checkpoint`) and ground-truth "oracle" boxes (:class:`OracleProposals`, analysis only).
:class:`ProposalModule` makes any of them a TensorDict module (``agentview_image`` -> ``proposals``,
``proposal_scores``).
"""

from __future__ import annotations

from viola_rl.proposals.base import DEFAULT_K, ProposalModel, ProposalModule, ResizedProposals, filter_and_pad
from viola_rl.proposals.oracle import OracleProposals
from viola_rl.proposals.recall import recall_at_k, recall_counts
from viola_rl.proposals.rpn import RPN_IMAGE_SIZE, SimRPN, load_pretrained_rpn, pretrained_proposals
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
    "load_pretrained_rpn",
    "load_torchvision_checkpoint",
    "pretrained_proposals",
    "recall_at_k",
    "recall_counts",
]
