"""The proposal interface: images -> exactly K boxes per image, with the paper's filtering.

Every source (the sim-pretrained RPN, a torchvision detection checkpoint, ground-truth "oracle" boxes) is a
:class:`ProposalModel`: ``raw_proposals(images)`` gives per-image candidate boxes and scores; ``forward``
applies :func:`filter_and_pad` (drop boxes with area >= H*W/4 or <= 16 px^2, NMS, top K by score, pad to K)
and returns ``(N, K, 4)`` float32 XYXY pixel boxes and ``(N, K)`` scores. :class:`ProposalModule` wraps a
model as a TensorDict module (``agentview_image`` in, ``proposals`` / ``proposal_scores`` out) that also takes
``(B, T, 3, H, W)`` inputs.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchvision.ops import nms

logger = logging.getLogger(__name__)

DEFAULT_K = 20
MIN_AREA = 16.0  # px^2; boxes with area <= this are dropped (paper)
MAX_AREA_FRACTION = 0.25  # boxes with area >= H*W/4 are dropped (paper)
NMS_IOU = 0.5  # the paper does not give its threshold; 0.5 frees slots for distinct objects at K = 20


def filter_and_pad(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    image_size: tuple[int, int],
    k: int = DEFAULT_K,
    nms_iou: float | None = NMS_IOU,
    min_area: float = MIN_AREA,
    max_area_fraction: float = MAX_AREA_FRACTION,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One image's candidates (n, 4) XYXY + (n,) scores -> exactly (k, 4) boxes and (k,) scores.

    Order of operations: clip to the image, drop area <= ``min_area`` or >= ``max_area_fraction`` * H * W,
    NMS at ``nms_iou`` (None skips it), keep the top ``k`` by score (descending, ties by input order).
    Padding when fewer than ``k`` survive is deterministic: the kept boxes are repeated cyclically in score
    order with score 0; with none kept, a centred box of a quarter of the image side is used (score 0).
    """
    if boxes.ndim != 2 or boxes.shape[-1] != 4 or scores.shape != boxes.shape[:1]:
        raise ValueError(
            f"expected boxes (n, 4) and scores (n,), got {tuple(boxes.shape)} and {tuple(scores.shape)}"
        )
    h, w = image_size
    boxes = boxes.float().clone()
    scores = scores.float()
    boxes[:, 0::2] = boxes[:, 0::2].clamp(0, w)
    boxes[:, 1::2] = boxes[:, 1::2].clamp(0, h)
    area = (boxes[:, 2] - boxes[:, 0]).clamp(min=0) * (boxes[:, 3] - boxes[:, 1]).clamp(min=0)
    keep = (area > min_area) & (area < max_area_fraction * h * w)
    boxes, scores = boxes[keep], scores[keep]
    if nms_iou is not None and boxes.shape[0] > 1:
        idx = nms(boxes, scores, nms_iou)  # sorted by decreasing score
    else:
        idx = torch.sort(scores, descending=True, stable=True).indices
    idx = idx[:k]
    boxes, scores = boxes[idx], scores[idx]
    n = boxes.shape[0]
    if n < k:
        if n == 0:
            s = max(h, w) / 8.0
            fill = torch.tensor([[w / 2 - s, h / 2 - s, w / 2 + s, h / 2 + s]], dtype=torch.float32)
        else:
            fill = boxes
        reps = torch.arange(k - n) % fill.shape[0]
        boxes = torch.cat([boxes, fill[reps].to(boxes.device)])
        scores = torch.cat([scores, torch.zeros(k - n, dtype=scores.dtype, device=scores.device)])
    return boxes, scores


class ProposalModel(nn.Module):
    """Base class of proposal sources: ``forward(images (N, 3, H, W) uint8) -> (boxes (N, K, 4), scores (N, K))``.

    Subclasses implement ``raw_proposals(images) -> (list of (n_i, 4) boxes, list of (n_i,) scores)``.
    """

    k: int = DEFAULT_K
    nms_iou: float | None = NMS_IOU

    @property
    def max_k(self) -> int | None:
        """The most candidate boxes a frame gets from :meth:`raw_proposals` (None: no fixed bound)."""
        return None

    def raw_proposals(self, images: torch.Tensor) -> tuple[Sequence[torch.Tensor], Sequence[torch.Tensor]]:
        raise NotImplementedError(f"{type(self).__name__} must implement raw_proposals(images)")

    def configure(self, k: int | None = None, nms_iou: float | None | str = "keep") -> ProposalModel:
        """Set the number of boxes ``k`` and the NMS IoU (None: no extra NMS); returns self."""
        if k is not None:
            if k < 1:
                raise ValueError(
                    f"k (proposals kept per frame) must be >= 1, got {k}; pass num_proposals / --k >= 1"
                )
            if self.max_k is not None and k > self.max_k:
                raise ValueError(
                    f"k={k} is more boxes than {type(self).__name__} gives per frame ({self.max_k}); the rest would "
                    f"be padding: pass num_proposals / --k <= {self.max_k}"
                )
            self.k = int(k)
        if nms_iou != "keep":
            self.nms_iou = nms_iou
        return self

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images (N, 3, H, W), got shape {tuple(images.shape)}")
        h, w = images.shape[-2:]
        if images.shape[0] == 0:
            return images.new_zeros((0, self.k, 4), dtype=torch.float32), images.new_zeros(
                (0, self.k), dtype=torch.float32
            )
        raw_boxes, raw_scores = self.raw_proposals(images)
        out = [filter_and_pad(b, s, (h, w), self.k, self.nms_iou) for b, s in zip(raw_boxes, raw_scores)]
        return torch.stack([o[0] for o in out]), torch.stack([o[1] for o in out])


class ResizedProposals(ProposalModel):
    """Runs ``model`` on frames bilinearly resized to ``size`` (the size it was trained at) and scales its boxes
    back to the frame; filtering and padding then happen at the frame's own size."""

    def __init__(self, model: ProposalModel, size: int) -> None:
        super().__init__()
        self.model, self.size = model, int(size)

    @property
    def max_k(self) -> int | None:
        return self.model.max_k

    def raw_proposals(self, images: torch.Tensor) -> tuple[Sequence[torch.Tensor], Sequence[torch.Tensor]]:
        scale = self.size / images.shape[-1]
        big = torch.nn.functional.interpolate(images.float(), size=self.size, mode="bilinear")
        boxes, scores = self.model.raw_proposals(big.round().clamp(0, 255).to(torch.uint8))
        return [b / scale for b in boxes], list(scores)


class _FlattenTime(nn.Module):
    """Runs a ProposalModel on (..., 3, H, W) inputs by folding the leading dimensions into one batch."""

    def __init__(self, model: ProposalModel, chunk: int = 256):
        super().__init__()
        self.model = model
        self.chunk = chunk

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if images.ndim < 4 or images.shape[-3] != 3:
            raise ValueError(f"expected images (..., 3, H, W) channels-first, got {tuple(images.shape)}")
        lead = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])
        parts = [self.model(flat[i : i + self.chunk]) for i in range(0, max(flat.shape[0], 1), self.chunk)]
        boxes = torch.cat([p[0] for p in parts]) if parts else flat.new_zeros((0, self.model.k, 4))
        scores = torch.cat([p[1] for p in parts]) if parts else flat.new_zeros((0, self.model.k))
        k = boxes.shape[-2]
        return boxes.reshape(*lead, k, 4), scores.reshape(*lead, k)


class ProposalModule(TensorDictModule):
    """TensorDict module: reads CHW uint8 images (any batch shape, e.g. (B, T)), writes boxes and scores.

    ``ProposalModule(load_pretrained_rpn())`` reads ``agentview_image`` and writes ``proposals`` (..., K, 4)
    and ``proposal_scores`` (..., K).
    """

    def __init__(
        self,
        model: ProposalModel,
        in_key: str = "agentview_image",
        out_keys: Sequence[str] = ("proposals", "proposal_scores"),
        chunk: int = 256,
    ):
        if len(out_keys) != 2:
            raise ValueError(f"out_keys must name (boxes, scores), got {out_keys}")
        super().__init__(_FlattenTime(model, chunk), in_keys=[in_key], out_keys=list(out_keys))

    @property
    def proposal_model(self) -> ProposalModel:
        return self.module.model
