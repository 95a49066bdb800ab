from __future__ import annotations

import h5py
import numpy as np
import torch

from viola_rl.proposals.dataset import propose_dataset
from viola_rl.proposals.rpn import SimRPN


def _make_dataset(path, lengths=(5, 3)):
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for i, t in enumerate(lengths):
            obs = data.create_group(f"demo_{i}/obs")
            obs.create_dataset("agentview_image", data=rng.integers(0, 256, (t, 32, 32, 3), dtype=np.uint8))


def test_propose_dataset_writes_resumes_and_recomputes(tmp_path):
    path = tmp_path / "demo.hdf5"
    _make_dataset(path)
    torch.manual_seed(0)
    model = SimRPN(width=8, channels=16).eval()
    assert propose_dataset(path, model, "test_src", k=6, batch_size=2, progress=False) == dict(
        written=2, skipped=0
    )
    with h5py.File(path, "r") as f:
        obs = f["data/demo_0/obs"]
        assert obs["proposals"].shape == (5, 6, 4) and obs["proposals"].dtype == np.float32
        assert obs["proposal_scores"].shape == (5, 6) and obs["proposal_scores"].dtype == np.float32
        assert f["data/demo_1/obs/proposals"].shape == (3, 6, 4)
        assert obs["proposals"].attrs["source"] == "test_src" and obs["proposals"].attrs["k"] == 6
        assert f["data"].attrs["proposal_k"] == 6 and f["data"].attrs["proposal_source"] == "test_src"
        assert not any(k.endswith("__tmp") for k in obs.keys())
        first = obs["proposals"][()]
        expected = model.configure(k=6)(torch.from_numpy(obs["agentview_image"][()]).permute(0, 3, 1, 2))[0]
        np.testing.assert_allclose(first, expected.numpy())
    assert propose_dataset(path, model, "test_src", k=6, progress=False) == dict(written=0, skipped=2)
    assert propose_dataset(path, model, "test_src", k=4, progress=False) == dict(written=2, skipped=0)
    with h5py.File(path, "r") as f:
        assert f["data/demo_0/obs/proposals"].shape == (5, 4, 4)
