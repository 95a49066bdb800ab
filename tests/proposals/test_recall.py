from __future__ import annotations

import math

import torch

from viola_rl.proposals.recall import admissible, recall_at_k, recall_by_slot, recall_counts


def test_recall_hand_made_case():
    # image 0: GT A=[0,0,10,10], B=[20,20,40,40]; image 1: GT C=[50,50,60,70] (+ one invalid slot)
    gt = torch.tensor(
        [
            [[0, 0, 10, 10], [20, 20, 40, 40], [0, 0, 0, 0]],
            [[50, 50, 60, 70], [0, 0, 0, 0], [1, 1, 5, 5]],
        ],
        dtype=torch.float32,
    )
    valid = torch.tensor([[True, True, False], [True, False, False]])
    props = torch.tensor(
        [
            # rank 1 hits B (IoU 1), rank 2 overlaps A with IoU 0.25 (miss), rank 3 hits A with IoU 0.81
            [[20, 20, 40, 40], [0, 0, 5, 5], [0, 0, 9, 9]],
            # rank 1 misses, rank 2 hits C with IoU exactly 0.5 (counts), rank 3 duplicate
            [[100, 100, 110, 110], [50, 50, 60, 60], [50, 50, 60, 60]],
        ],
        dtype=torch.float32,
    )
    hits, total = recall_counts(props, gt, valid, ks=(1, 2, 3))
    assert total == 3
    assert hits.tolist() == [1, 2, 3]
    r = recall_at_k(props, gt, valid, ks=(1, 2, 3))
    assert r == {1: 1 / 3, 2: 2 / 3, 3: 1.0}
    # per slot at K=2: slot 0 is A in image 0 (missed: its hit is rank 3) and C in image 1 (hit at rank 2);
    # slot 1 is B, seen once and hit; slot 2 never valid
    hits, seen = recall_by_slot(props, gt, valid, k=2)
    assert hits.tolist() == [1, 1, 0] and seen.tolist() == [2, 1, 0]
    hits, seen = recall_by_slot(props, gt, valid, k=3)
    assert hits.tolist() == [2, 1, 0]


def test_recall_without_ground_truth_is_nan_and_admissible_filter():
    r = recall_at_k(torch.zeros(1, 2, 4), torch.zeros(1, 1, 4), torch.zeros(1, 1, dtype=torch.bool), ks=(1,))
    assert math.isnan(r[1])
    gt = torch.tensor([[[0, 0, 4, 4], [0, 0, 10, 10], [0, 0, 64, 64]]], dtype=torch.float32)
    ok = admissible(gt, torch.ones(1, 3, dtype=torch.bool), (128, 128))
    assert ok.tolist() == [[False, True, False]]


def test_draw_samples_writes_ground_truth_red_and_proposals_green_in_the_saved_png(tmp_path):
    import cv2
    import numpy as np

    from viola_rl.proposals.recall import draw_samples

    img = np.full((16, 16, 3), 255, np.uint8)  # RGB frame, white
    gts = np.array([[2, 2, 8, 8]], np.float32)
    props = np.array([[9, 9, 15, 15]], np.float32)
    path = draw_samples([("", img, props, gts)], tmp_path / "samples.png")
    rgb = cv2.imread(str(path))[..., ::-1]
    assert rgb.shape == (32, 4 * 32, 3)  # one 2x tile, padded to the 4-column grid
    assert tuple(rgb[4, 8]) == (255, 0, 0)  # top edge of the ground-truth box
    assert tuple(rgb[18, 24]) == (0, 255, 0)  # top edge of the proposal
    assert not list(tmp_path.glob(".*"))
