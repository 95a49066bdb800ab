from __future__ import annotations

import json

import pytest
import torch

from viola_rl.proposals.pretrain import _zoom, augment, build_parser, init_from
from viola_rl.proposals.rpn import SimRPN


def test_init_from_single_level_copies_matching_tensors(tmp_path):
    torch.manual_seed(0)
    old = SimRPN(width=8, channels=16, anchor_sizes=(8, 16), aspect_ratios=(1.0,))
    path = tmp_path / "old.pt"
    torch.save(old.state_dict(), path)
    (tmp_path / "old.json").write_text(json.dumps({"command": "viola-rl rpn pretrain --seed 3", "seed": 3}))
    torch.manual_seed(1)
    new = SimRPN(width=8, channels=16, anchor_sizes=(8, 16), aspect_ratios=(1.0,), fine_anchor_sizes=(4,))
    info = init_from(new, path)
    assert torch.equal(new.backbone.body[0][0].weight, old.backbone.body[0][0].weight)
    # the single-level head becomes the stride-8 head; the stride-4 head and the FPN step start fresh
    assert torch.equal(new.rpn.head[1].cls_logits.weight, old.rpn.head.cls_logits.weight)
    assert torch.equal(new.rpn.head[1].conv[0][0].weight, old.rpn.head.conv[0][0].weight)
    assert {"fine", "rpn.head.0"} <= set(info["fresh_modules"])
    assert info["init_card"]["seed"] == 3 and info["init_card"]["command"].endswith("--seed 3")


def test_init_from_rejects_unrelated_state_dict(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"foo.weight": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="no tensor matches"):
        init_from(SimRPN(width=8, channels=16), path)


def test_parser_defaults_are_two_level_and_single_level_is_reachable():
    args = build_parser().parse_args([])
    assert args.fine_anchor_sizes and min(args.fine_anchor_sizes) < min(args.anchor_sizes)
    one = build_parser().parse_args(["--fine-anchor-sizes"])
    assert one.fine_anchor_sizes == []


def test_zoom_crop_boxes_follow_the_pixels_and_cut_objects_keep_their_visible_part():
    img = torch.zeros(3, 128, 128, dtype=torch.uint8)
    img[:, 80:100, 70:90] = 255  # object A, inside the crop below
    img[:, 60:70, 20:40] = 255  # object B, half cut by the crop's left edge
    boxes = torch.tensor(
        [
            [70.0, 80.0, 90.0, 100.0],
            [20.0, 60.0, 40.0, 70.0],
            [0.0, 0.0, 10.0, 10.0],  # out of view
            [90.0, 100.0, 110.0, 120.0],  # only a 4 x 4 px corner in view (4%): still its visible part
            [93.5, 30.0, 100.0, 50.0],  # a half-pixel column in view (1 px after the zoom): dropped
        ]
    )
    # crop side 64 (zoom 0.5, r0 = 1) at x0 = 30, y0 = 40: pixels and boxes scale by 2
    out, kept = _zoom(img, boxes, 0.5, torch.tensor([1.0, 30 / 65, 40 / 65]))
    assert out.shape == img.shape
    expected = torch.tensor(
        [
            [80.0, 80.0, 120.0, 120.0],  # (70 - 30, 80 - 40, ...) * 2
            [0.0, 40.0, 20.0, 60.0],  # only x 30..40 of B stays in view
            [120.0, 120.0, 128.0, 128.0],
        ]
    )
    assert kept.shape == (3, 4) and torch.allclose(kept, expected)
    assert (
        out[:, 85:115, 85:115].min() == 255 and out[:, 45:55, 2:18].min() == 255
    )  # the pixels moved with them


def test_zoom_augmentation_off_leaves_the_random_stream_unchanged():
    imgs = torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
    boxes = [torch.tensor([[2.0, 2.0, 20.0, 20.0]])] * 3
    a, ba = augment(imgs, boxes, torch.Generator().manual_seed(1))
    b, bb = augment(imgs, boxes, torch.Generator().manual_seed(1), zoom=0.0)
    assert torch.equal(a, b) and all(torch.equal(x, y) for x, y in zip(ba, bb))
