"""Proposals from a torchvision detection checkpoint on local disk (e.g. a COCO Faster R-CNN state dict).

Only the detector's transform, backbone and RPN are used: its class-agnostic RPN proposals (boxes + objectness)
are the candidates; the ROI heads (classes) are ignored. Nothing is downloaded: the architecture is built with
``weights=None, weights_backbone=None`` and the state dict is read with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from torchvision.models import detection

from viola_rl.modules.saved import load_weights_only
from viola_rl.proposals.base import ProposalModel

logger = logging.getLogger(__name__)

ARCHITECTURES = (
    "fasterrcnn_resnet50_fpn",
    "fasterrcnn_resnet50_fpn_v2",
    "fasterrcnn_mobilenet_v3_large_fpn",
    "fasterrcnn_mobilenet_v3_large_320_fpn",
    "maskrcnn_resnet50_fpn",
)


class TorchvisionRPNProposals(ProposalModel):
    """Class-agnostic proposals of a torchvision ``GeneralizedRCNN`` detector's RPN, in input-pixel XYXY."""

    def __init__(self, detector: detection.generalized_rcnn.GeneralizedRCNN):
        super().__init__()
        self.detector = detector.eval()

    @torch.no_grad()
    def raw_proposals(self, images: torch.Tensor):
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        sizes = [tuple(x.shape[-2:])] * x.shape[0]
        image_list, _ = self.detector.transform(list(x))
        feats = self.detector.backbone(image_list.tensors)
        rpn = self.detector.rpn
        feat_list = list(feats.values())
        objectness, deltas = rpn.head(feat_list)
        anchors = rpn.anchor_generator(image_list, feat_list)
        num_per_level = [o[0].numel() for o in objectness]
        objectness, deltas = detection.rpn.concat_box_prediction_layers(objectness, deltas)
        boxes = rpn.box_coder.decode(deltas, anchors).view(len(anchors), -1, 4)
        boxes, scores = rpn.filter_proposals(boxes, objectness, image_list.image_sizes, num_per_level)
        out = []
        for b, resized in zip(boxes, image_list.image_sizes):  # back to input pixels
            (h, w), (rh, rw) = sizes[0], resized
            out.append(b * torch.tensor([w / rw, h / rh, w / rw, h / rh], dtype=b.dtype))
        return out, list(scores)


def load_torchvision_checkpoint(
    path: str | Path, arch: str = "fasterrcnn_resnet50_fpn", num_classes: int | None = None
) -> TorchvisionRPNProposals:
    """Build ``arch`` without downloading anything, load the state dict at ``path``, use its RPN.

    ``num_classes`` defaults to the value the checkpoint's box predictor implies (91 for COCO).
    """
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown detector architecture {arch!r}; choose one of {ARCHITECTURES}")
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"detection checkpoint not found: {path}")
    state = load_weights_only(path, "detection checkpoint", "pass a torchvision detection model's state dict")
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]  # torchvision reference-scripts checkpoints
    if num_classes is None:
        key = "roi_heads.box_predictor.cls_score.weight"
        num_classes = int(state[key].shape[0]) if key in state else 91
    model = getattr(detection, arch)(weights=None, weights_backbone=None, num_classes=num_classes)
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shape mismatches
        raise ValueError(
            f"{path} does not match {arch}: {exc}. Pass the architecture the checkpoint was trained with (arch=...)"
        ) from exc
    needed = [k for k in missing if k.startswith(("backbone.", "rpn."))]
    if needed or unexpected:
        raise ValueError(
            f"{path} does not match {arch}: missing {needed[:5]}... unexpected {unexpected[:5]}... "
            "pass the architecture the checkpoint was trained with (arch=...)"
        )
    logger.info("loaded %s from %s (%d classes; RPN used class-agnostically)", arch, path, num_classes)
    return TorchvisionRPNProposals(model)
