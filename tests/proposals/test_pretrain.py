from __future__ import annotations

import json

import pytest
import torch

from viola_rl.proposals.pretrain import build_parser, init_from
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
