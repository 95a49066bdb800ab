from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from viola_rl.proposals.base import ProposalModel, ProposalModule, filter_and_pad


class FixedProposals(ProposalModel):
    """Returns the same candidates for every image."""

    def __init__(self, boxes, scores, k=4):
        super().__init__()
        self.boxes = torch.tensor(boxes, dtype=torch.float32)
        self.scores = torch.tensor(scores, dtype=torch.float32)
        self.k = k

    def raw_proposals(self, images):
        n = images.shape[0]
        return [self.boxes] * n, [self.scores] * n


def test_filter_drops_too_small_and_too_large_boxes():
    boxes = torch.tensor(
        [
            [0, 0, 4, 4],  # area 16: dropped (<= 16)
            [0, 0, 5, 4],  # area 20: kept
            [0, 0, 64, 64],  # area 4096 = H*W/4 for 128 px: dropped (>=)
            [0, 0, 63, 64],  # area 4032: kept
        ],
        dtype=torch.float32,
    )
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6])
    out, s = filter_and_pad(boxes, scores, (128, 128), k=2, nms_iou=None)
    assert torch.equal(out, boxes[[1, 3]])
    assert torch.allclose(s, torch.tensor([0.8, 0.6]))


def test_filter_nms_and_top_k_by_score():
    boxes = torch.tensor(
        [[10, 10, 30, 30], [11, 11, 31, 31], [50, 50, 70, 70], [80, 80, 100, 100]], dtype=torch.float32
    )
    scores = torch.tensor([0.5, 0.9, 0.3, 0.7])
    out, s = filter_and_pad(boxes, scores, (128, 128), k=2, nms_iou=0.7)
    # box 0 is suppressed by the overlapping higher-scoring box 1; top 2 of the rest by score
    assert torch.equal(out, boxes[[1, 3]])
    assert torch.allclose(s, torch.tensor([0.9, 0.7]))


def test_filter_clips_to_image_before_area_test():
    boxes = torch.tensor([[-10, -10, 3, 3], [120, 120, 140, 140]], dtype=torch.float32)
    out, s = filter_and_pad(boxes, torch.tensor([0.9, 0.8]), (128, 128), k=1)
    assert torch.equal(
        out, torch.tensor([[120.0, 120.0, 128.0, 128.0]])
    )  # first box clipped to 3x3 -> dropped


def test_padding_is_deterministic_cyclic_with_zero_scores():
    boxes = torch.tensor([[10, 10, 30, 30], [50, 50, 70, 70]], dtype=torch.float32)
    out, s = filter_and_pad(boxes, torch.tensor([0.4, 0.6]), (128, 128), k=5)
    assert out.shape == (5, 4) and s.shape == (5,)
    assert torch.equal(out, boxes[[1, 0, 1, 0, 1]])
    assert torch.allclose(s, torch.tensor([0.6, 0.4, 0.0, 0.0, 0.0]))


def test_padding_with_no_candidates_uses_centre_box():
    out, s = filter_and_pad(torch.zeros(0, 4), torch.zeros(0), (64, 64), k=3)
    assert torch.equal(out, torch.tensor([[24.0, 24.0, 40.0, 40.0]] * 3))
    assert torch.equal(s, torch.zeros(3))


def test_filter_rejects_bad_shapes():
    with pytest.raises(ValueError, match="expected boxes"):
        filter_and_pad(torch.zeros(3, 5), torch.zeros(3), (64, 64))


def test_model_forward_shapes_and_errors():
    model = FixedProposals([[1, 1, 20, 20], [30, 30, 50, 60]], [0.2, 0.9], k=4)
    boxes, scores = model(torch.zeros(3, 3, 64, 64, dtype=torch.uint8))
    assert boxes.shape == (3, 4, 4) and scores.shape == (3, 4)
    assert boxes.dtype == torch.float32
    assert torch.equal(boxes[0, 0], torch.tensor([30.0, 30.0, 50.0, 60.0]))
    with pytest.raises(ValueError, match=r"\(N, 3, H, W\)"):
        model(torch.zeros(3, 64, 64, 3, dtype=torch.uint8))
    assert model.configure(k=2)(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))[0].shape == (1, 2, 4)


def test_tensordict_module_default_keys_and_time_dimension():
    model = FixedProposals([[1, 1, 20, 20]], [0.5], k=3)
    module = ProposalModule(model)
    td = TensorDict({"agentview_image": torch.zeros(2, 5, 3, 32, 32, dtype=torch.uint8)}, batch_size=[2, 5])
    out = module(td)
    assert out["proposals"].shape == (2, 5, 3, 4)
    assert out["proposal_scores"].shape == (2, 5, 3)
    assert module.in_keys == ["agentview_image"]
    assert set(module.out_keys) == {"proposals", "proposal_scores"}
    custom = ProposalModule(model, in_key="img", out_keys=("b", "s"), chunk=3)
    td2 = custom(TensorDict({"img": torch.zeros(7, 3, 32, 32, dtype=torch.uint8)}, batch_size=[7]))
    assert td2["b"].shape == (7, 3, 4)


def test_resized_proposals_scale_boxes_back_to_the_frame():
    import torch

    from viola_rl.proposals.base import ProposalModel, ResizedProposals

    class FixedBoxes(ProposalModel):
        """Always proposes the same 40x40 box at (20, 20) of a 128 px frame, and records the input size."""

        def raw_proposals(self, images):
            self.seen = tuple(images.shape[-2:])
            box = torch.tensor([[20.0, 20.0, 60.0, 60.0]])
            return [box] * images.shape[0], [torch.ones(1)] * images.shape[0]

    inner = FixedBoxes()
    model = ResizedProposals(inner, 128).configure(k=3)
    boxes, scores = model(torch.zeros(2, 3, 64, 64, dtype=torch.uint8))
    assert inner.seen == (128, 128)
    assert boxes.shape == (2, 3, 4) and scores.shape == (2, 3)
    assert torch.allclose(boxes[:, 0], torch.tensor([10.0, 10.0, 30.0, 30.0]))
