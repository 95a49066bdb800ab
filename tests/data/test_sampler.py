from __future__ import annotations

from pathlib import Path

import pytest
import torch

from viola_rl.data.sampler import SequenceDataset
from viola_rl.data.synthetic import write_synthetic

# lengths shorter and longer than the window; demo_9 is the valid split
LENGTHS = [3, 12, 25, 7, 10, 4, 15, 9, 30, 6]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("s") / "s.hdf5", LENGTHS, image_size=8)


def _check_windows(batch, seq_len: int) -> None:
    code = batch["robot0_joint_pos"][..., 0].long()  # 1000 * episode + step
    ep, step = code // 1000, code % 1000
    mask = batch["mask"]
    assert mask.dtype == torch.bool and mask.shape == batch.shape
    for b in range(batch.shape[0]):
        # one episode per window: never crosses an episode boundary
        assert (ep[b] == ep[b, 0]).all()
        assert (batch["episode"][b] == batch["episode"][b, 0]).all()
        n_pad = int((~mask[b]).sum())
        # padding only at the start, and only when the window reaches before step 0
        assert mask[b, n_pad:].all() and not mask[b, :n_pad].any()
        real = step[b, n_pad:]
        assert (real == torch.arange(real[0], real[0] + seq_len - n_pad)).all()
        if n_pad:
            assert real[0] == 0
            # padded frames repeat the first frame (all keys)
            for key in ("agentview_image", "action", "robot0_gripper_qpos"):
                assert (batch[key][b, :n_pad] == batch[key][b, n_pad]).all()
        assert int(batch["step"][b, -1]) == int(step[b, -1])


@pytest.mark.parametrize("storage", ["memory", "memmap"])
def test_shapes_mask_and_boundaries(dataset: Path, storage: str, tmp_path: Path) -> None:
    with SequenceDataset(
        dataset, batch_size=64, seq_len=10, storage=storage, scratch_dir=tmp_path, seed=0
    ) as ds:
        assert len(ds) == sum(LENGTHS) and ds.num_episodes == len(LENGTHS)
        batch = ds.sample()
        assert batch.shape == (64, 10)
        assert batch["agentview_image"].shape == (64, 10, 3, 8, 8)
        assert batch["action"].shape == (64, 10, 4)
        _check_windows(batch, 10)
        assert (~batch["mask"]).any(), "with short episodes some windows must be padded"
    # a second memmap dataset on the same scratch dir must not collide ("file already exists")
    with SequenceDataset(dataset, batch_size=4, storage=storage, scratch_dir=tmp_path) as ds2:
        assert ds2.sample().shape == (4, 10)


def test_uniform_over_window_end_steps(dataset: Path) -> None:
    ds = SequenceDataset(dataset, batch_size=500, seq_len=5, seed=1)
    counts = torch.zeros(len(LENGTHS))
    for batch in ds.iter_batches(8):
        _check_windows(batch, 5)
        ep = batch["robot0_joint_pos"][:, -1, 0].long() // 1000
        counts += torch.bincount(ep, minlength=len(LENGTHS)).float()
    expected = torch.tensor(LENGTHS, dtype=torch.float) / sum(LENGTHS)
    assert torch.allclose(counts / counts.sum(), expected, atol=0.02)


def test_split_and_prefetch_and_transform(dataset: Path) -> None:
    seen: list[int] = []

    def tag(td):
        seen.append(td.shape[0])
        return td

    ds = SequenceDataset(dataset, split="valid", batch_size=8, seq_len=10, transform=tag, seed=0)
    assert ds.num_episodes == 1 and len(ds) == LENGTHS[9]
    batches = list(ds.iter_batches(5, prefetch=2))
    assert len(batches) == 5 and seen == [8] * 5
    for b in batches:
        assert (b["robot0_joint_pos"][..., 0] // 1000 == 9).all()
        _check_windows(b, 10)
    train = SequenceDataset(dataset, split="train", batch_size=8, seed=0, prefetch=2)  # torchrl's prefetch
    assert train.num_episodes == 9
    for _ in range(3):
        b = train.sample()
        _check_windows(b, 10)
        assert not (b["robot0_joint_pos"][..., 0] // 1000 == 9).any()


def test_tensordict_source_is_reproducible(dataset: Path) -> None:
    from viola_rl.data.hdf5 import load_demos

    td = load_demos(dataset, ["robot0_joint_pos"])
    a = SequenceDataset(td, batch_size=16, seed=5).sample()
    b = SequenceDataset(td, batch_size=16, seed=5).sample()
    assert torch.equal(a["robot0_joint_pos"], b["robot0_joint_pos"])
