from __future__ import annotations

import pytest
import torch
from torchvision.models.detection import fasterrcnn_mobilenet_v3_large_320_fpn

from viola_rl.proposals.torchvision_ckpt import load_torchvision_checkpoint


def test_torchvision_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    det = fasterrcnn_mobilenet_v3_large_320_fpn(weights=None, weights_backbone=None).eval()
    path = tmp_path / "frcnn.pt"
    torch.save(det.state_dict(), path)
    props = load_torchvision_checkpoint(path, arch="fasterrcnn_mobilenet_v3_large_320_fpn").configure(k=7)
    # the loaded detector has exactly the saved weights
    for (k1, v1), (k2, v2) in zip(det.state_dict().items(), props.detector.state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2)
    boxes, scores = props(torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8))
    assert boxes.shape == (2, 7, 4) and scores.shape == (2, 7)
    assert (boxes >= 0).all() and (boxes <= 64).all()  # mapped back to input pixels


def test_torchvision_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_torchvision_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="unknown detector architecture"):
        load_torchvision_checkpoint(tmp_path / "missing.pt", arch="yolo")
    torch.save({"rpn.head.conv.weight": torch.zeros(1)}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="does not match"):
        load_torchvision_checkpoint(tmp_path / "bad.pt", arch="fasterrcnn_mobilenet_v3_large_320_fpn")
