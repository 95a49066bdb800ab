from __future__ import annotations

import json

import pytest
import torch

from viola_rl.proposals.rpn import DEFAULT_WEIGHTS, SimRPN, load_pretrained_rpn


def test_sim_rpn_shapes_and_training_losses():
    torch.manual_seed(0)
    model = SimRPN().configure(k=10)
    model.eval()
    boxes, scores = model(torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8))
    assert boxes.shape == (2, 10, 4) and scores.shape == (2, 10)
    assert (boxes >= 0).all() and (boxes <= 64).all()
    assert (scores[:, :-1] >= scores[:, 1:]).all()  # sorted by score
    model.train()
    targets = [
        {"boxes": torch.tensor([[5.0, 5.0, 25.0, 30.0]])},
        {"boxes": torch.tensor([[30.0, 30.0, 60.0, 50.0]])},
    ]
    losses = model.losses(torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8), targets)
    assert set(losses) == {"loss_objectness", "loss_rpn_box_reg"}
    total = sum(losses.values())
    total.backward()
    assert torch.isfinite(total)
    assert model.backbone.body[0][0].weight.grad.abs().sum() > 0


def test_checkpoint_round_trip_with_card(tmp_path):
    torch.manual_seed(1)
    model = SimRPN(width=16, channels=32, anchor_sizes=(8, 16), aspect_ratios=(1.0,)).eval()
    path = tmp_path / "rpn.pt"
    torch.save(model.state_dict(), path)
    (tmp_path / "rpn.json").write_text(json.dumps({"model_config": model.config}))
    loaded = load_pretrained_rpn(path)
    assert not loaded.training
    x = torch.randint(0, 256, (1, 3, 64, 64), dtype=torch.uint8)
    b0, s0 = model(x)
    b1, s1 = loaded(x)
    assert torch.equal(b0, b1) and torch.equal(s0, s1)


def test_missing_weights_error_says_what_to_do(tmp_path):
    with pytest.raises(FileNotFoundError, match="rpn pretrain"):
        load_pretrained_rpn(tmp_path / "nope.pt")


def test_shipped_weights_load_and_propose():
    assert DEFAULT_WEIGHTS.exists(), "shipped weights missing: run `viola-rl rpn pretrain`"
    card = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    assert "command" in card and "seed" in card and "training_data" in card
    model = load_pretrained_rpn()
    boxes, scores = model(torch.randint(0, 256, (1, 3, 128, 128), dtype=torch.uint8))
    assert boxes.shape == (1, 20, 4) and scores.shape == (1, 20)


def test_two_level_rpn_proposes_small_boxes_and_trains_both_levels(tmp_path):
    torch.manual_seed(2)
    model = SimRPN(width=16, channels=32, anchor_sizes=(16, 32), fine_anchor_sizes=(4, 8)).configure(k=10)
    model.eval()
    x = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    image_list, feats, _ = model._features(x)
    assert [tuple(f.shape[-2:]) for f in feats.values()] == [(16, 16), (8, 8)]  # strides 4 and 8
    boxes, scores = model(x)
    assert boxes.shape == (2, 10, 4) and scores.shape == (2, 10)
    model.train()
    targets = [
        {"boxes": torch.tensor([[10.0, 10.0, 16.0, 15.0]])},
        {"boxes": torch.tensor([[5.0, 5.0, 40.0, 30.0]])},
    ]
    losses = model.losses(x, targets)
    sum(losses.values()).backward()
    heads = model.rpn.head
    assert heads[0].cls_logits.weight.grad.abs().sum() > 0  # the stride-4 head gets the small object
    assert model.fine.lateral.weight.grad.abs().sum() > 0
    # the card's model_config rebuilds the same two-level model
    model.eval()
    path = tmp_path / "rpn2.pt"
    torch.save(model.state_dict(), path)
    (tmp_path / "rpn2.json").write_text(json.dumps({"model_config": model.config}))
    loaded = load_pretrained_rpn(path).configure(k=10)
    b1, s1 = loaded(x)
    b0, s0 = model(x)
    assert torch.equal(b0, b1) and torch.equal(s0, s1)


def test_cached_anchors_match_the_generator_across_batch_sizes():
    from torchvision.models.detection.image_list import ImageList

    torch.manual_seed(3)
    model = SimRPN(width=8, channels=16, anchor_sizes=(16, 32), fine_anchor_sizes=(4, 8)).eval()
    x = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8)
    image_list, feats, _ = model._features(x)
    feats = list(feats.values())
    cached = model._anchors(image_list, feats)
    direct = model.rpn.anchor_generator(ImageList(image_list.tensors, image_list.image_sizes), feats)
    assert len(cached) == 3 and all(torch.equal(a, b) for a, b in zip(cached, direct))
    b3, s3 = model(x)
    b1, s1 = model(x[1:2])  # different batch size, same frame size: same anchors, same result
    assert torch.allclose(b3[1], b1[0]) and torch.allclose(s3[1], s1[0])
    b32, _ = model(torch.randint(0, 256, (1, 3, 32, 32), dtype=torch.uint8))  # new frame size: rebuilt
    assert (b32 <= 32).all()


def test_the_weights_card_sets_the_proposal_nms_and_older_cards_keep_the_default(tmp_path):
    from viola_rl.proposals.base import NMS_IOU
    from viola_rl.proposals.rpn import pretrained_proposals

    torch.manual_seed(0)
    for name, card, expected in [
        ("new", {"model_config": {"width": 8, "channels": 16}, "proposal_nms_iou": 0.4}, 0.4),
        ("old", {"model_config": {"width": 8, "channels": 16}}, NMS_IOU),
    ]:
        path = tmp_path / f"{name}.pt"
        torch.save(SimRPN(width=8, channels=16).state_dict(), path)
        path.with_suffix(".json").write_text(json.dumps(card))
        assert load_pretrained_rpn(path).nms_iou == expected
        small = pretrained_proposals(64, k=5, path=path)  # upsampling wrapper: its own filter uses it too
        assert small.nms_iou == expected and small.k == 5
