"""benchmarks/proposal_coverage.py's scoring: recall at K and K/2, flips between consecutive frames."""

import numpy as np


def test_coverage_counts_recall_by_rank_and_flips_only_over_visible_pairs(load_script):
    cov = load_script("benchmarks/proposal_coverage.py").coverage
    obj = np.array([10, 10, 20, 20], dtype=np.float32)
    far = np.array([40, 40, 50, 50], dtype=np.float32)
    # 4 frames, 2 slots; slot 1 is visible only in frame 3
    gt = np.zeros((4, 2, 4), dtype=np.float32)
    gt[:, 0] = obj
    gt[3, 1] = far
    valid = np.array([[1, 0], [1, 0], [1, 0], [1, 1]], dtype=bool)
    props = np.tile(np.array([0, 0, 2, 2], dtype=np.float32), (4, 4, 1))  # 4 proposals that cover nothing
    props[0, 0] = obj  # frame 0: the object is the top proposal
    props[1, 3] = obj  # frame 1: ranked 4th, inside K = 4 but not in K/2 = 2
    # frame 2: not covered; frame 3: covered again, and slot 1 covered at rank 2
    props[3, 1] = obj
    props[3, 0] = far
    c = cov(props, gt, valid, k=4)
    assert c["seen"].tolist() == [4, 1]
    assert c["hit_k"].tolist() == [3, 1]
    assert c["hit_half"].tolist() == [2, 1]
    # slot 0: covered, covered, not, covered -> 2 flips over 3 pairs; slot 1 has no visible pair
    assert c["flips"].tolist() == [2, 0] and c["pairs"].tolist() == [3, 0]
    assert np.allclose(c["best"][0], [1.0, 1.0, 0.0, 1.0]) and np.allclose(c["best"][1], [1.0])
