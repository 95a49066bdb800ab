"""Oracle proposals from ground-truth boxes, for analysis and ablations only (never for deployment).

The ground truth comes with the frames (e.g. ``gt_boxes`` / ``gt_boxes_valid`` from
``viola_envs.make_task(..., gt_boxes=True)``); optional pixel jitter and random extra boxes make the oracle
less perfect. Scores: 1 for ground-truth boxes, 0.5 for random extras, so the filtering keeps the real ones first.
"""

from __future__ import annotations

import torch

from viola_rl.proposals.base import ProposalModel


class OracleProposals(ProposalModel):
    """Proposals from given ground-truth boxes: call :meth:`set_ground_truth` before each forward.

    Args:
        jitter_px: uniform +-jitter (pixels) added to every coordinate.
        num_random: random extra boxes per image (side 8 px .. half the image side).
        seed: seed of the jitter / random-box generator (deterministic across runs).
    """

    def __init__(self, jitter_px: float = 0.0, num_random: int = 0, seed: int = 0, k: int = 20):
        super().__init__()
        self.jitter_px = float(jitter_px)
        self.num_random = int(num_random)
        self.generator = torch.Generator().manual_seed(seed)
        self.k = int(k)
        self._gt: tuple[torch.Tensor, torch.Tensor] | None = None

    def set_ground_truth(self, boxes: torch.Tensor, valid: torch.Tensor | None = None) -> OracleProposals:
        """``boxes`` (N, M, 4) XYXY pixels, ``valid`` (N, M) bool (default: all valid); returns self."""
        boxes = torch.as_tensor(boxes, dtype=torch.float32)
        if boxes.ndim != 3 or boxes.shape[-1] != 4:
            raise ValueError(f"ground-truth boxes must be (N, M, 4), got {tuple(boxes.shape)}")
        valid = (
            torch.ones(boxes.shape[:2], dtype=torch.bool)
            if valid is None
            else torch.as_tensor(valid, dtype=torch.bool)
        )
        self._gt = (boxes, valid)
        return self

    def raw_proposals(self, images: torch.Tensor):
        if self._gt is None:
            raise RuntimeError(
                "OracleProposals needs ground truth: call set_ground_truth(boxes, valid) first"
            )
        boxes, valid = self._gt
        if boxes.shape[0] != images.shape[0]:
            raise ValueError(f"ground truth for {boxes.shape[0]} images, but {images.shape[0]} images given")
        h, w = images.shape[-2:]
        out_b, out_s = [], []
        for b, v in zip(boxes, valid):
            b = b[v].clone()
            if self.jitter_px > 0:
                b += (torch.rand(b.shape, generator=self.generator) * 2 - 1) * self.jitter_px
            s = torch.ones(b.shape[0])
            if self.num_random > 0:
                side = 8 + torch.rand(self.num_random, 2, generator=self.generator) * (min(h, w) / 2 - 8)
                xy = torch.rand(self.num_random, 2, generator=self.generator) * torch.tensor([w, h])
                rnd = torch.cat([xy - side / 2, xy + side / 2], dim=1)
                b = torch.cat([b, rnd])
                s = torch.cat([s, torch.full((self.num_random,), 0.5)])
            out_b.append(b)
            out_s.append(s)
        return out_b, out_s
