from __future__ import annotations

import pytest
import torch

from viola_rl.proposals.oracle import OracleProposals


def test_oracle_returns_ground_truth_first_then_pads():
    gt = torch.tensor([[[10, 10, 30, 30], [40, 40, 60, 70], [0, 0, 0, 0]]], dtype=torch.float32)
    valid = torch.tensor([[True, True, False]])
    oracle = OracleProposals(k=4).set_ground_truth(gt, valid)
    boxes, scores = oracle(torch.zeros(1, 3, 128, 128, dtype=torch.uint8))
    assert boxes.shape == (1, 4, 4)
    assert {tuple(b) for b in boxes[0, :2].tolist()} == {(10, 10, 30, 30), (40, 40, 60, 70)}
    assert scores[0, :2].tolist() == [1.0, 1.0] and scores[0, 2:].tolist() == [0.0, 0.0]


def test_oracle_jitter_bounded_and_random_extras_deterministic():
    gt = torch.tensor([[[20, 20, 50, 50]]], dtype=torch.float32)
    a = OracleProposals(jitter_px=2.0, num_random=5, seed=3, k=6).set_ground_truth(gt)
    b = OracleProposals(jitter_px=2.0, num_random=5, seed=3, k=6).set_ground_truth(gt)
    img = torch.zeros(1, 3, 128, 128, dtype=torch.uint8)
    ba, sa = a(img)
    bb, _ = b(img)
    assert torch.equal(ba, bb)
    assert (ba[0, 0] - gt[0, 0]).abs().max() <= 2.0 and not torch.equal(ba[0, 0], gt[0, 0])
    assert sa[0, 0] == 1.0 and (sa[0, 1:] <= 0.5).all()


def test_oracle_requires_ground_truth():
    with pytest.raises(RuntimeError, match="set_ground_truth"):
        OracleProposals()(torch.zeros(1, 3, 32, 32, dtype=torch.uint8))
    with pytest.raises(ValueError, match="ground truth for 2 images"):
        OracleProposals().set_ground_truth(torch.zeros(2, 1, 4))(torch.zeros(1, 3, 32, 32, dtype=torch.uint8))
