"""viola_rl.atomic: an interrupted write leaves the old file or the new one, never a partial file."""

import json

import numpy as np
import pytest

from viola_rl.atomic import (
    atomic_path,
    atomic_torch_save,
    atomic_write_image,
    atomic_write_json,
    atomic_write_text,
)


def test_successful_block_replaces_the_target(tmp_path):
    target = tmp_path / "report.md"
    target.write_text("old")
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp != target
        tmp.write_text("new")
        assert target.read_text() == "old"  # nothing visible until the block ends
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.md"]


def test_failed_block_keeps_the_old_file_and_leaves_no_temporary_file(tmp_path):
    target = tmp_path / "results.json"
    target.write_text('{"old": true}')
    with pytest.raises(RuntimeError, match="killed mid-write"):
        with atomic_path(target) as tmp:
            tmp.write_text('{"new": ')  # a partial write
            raise RuntimeError("killed mid-write")
    assert target.read_text() == '{"old": true}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_failed_block_before_the_temporary_file_exists(tmp_path):
    target = tmp_path / "missing.txt"
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target):
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_temporary_file_keeps_the_suffix(tmp_path):
    target = tmp_path / "frames.npz"
    with atomic_path(target) as tmp:
        assert tmp.suffix == ".npz" and tmp.name.startswith(".frames.tmp")
        np.savez_compressed(tmp, x=np.arange(3))  # would append .npz to a name not ending in .npz
    with np.load(target) as d:
        np.testing.assert_array_equal(d["x"], np.arange(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames.npz"]


def test_parent_folder_is_created(tmp_path):
    target = tmp_path / "a" / "b" / "out.txt"
    assert atomic_write_text(target, "hello") == target
    assert target.read_text() == "hello"


def test_atomic_write_json_formatting(tmp_path):
    obj = {"b": 1, "a": [1, 2]}
    path = atomic_write_json(tmp_path / "x.json", obj)
    assert path.read_text() == json.dumps(obj, indent=2)
    atomic_write_json(path, obj, indent=1, sort_keys=True)
    assert path.read_text() == json.dumps(obj, indent=1, sort_keys=True)
    atomic_write_json(path, obj, indent=None)
    assert path.read_text() == json.dumps(obj)


def test_torch_save_round_trips_with_weights_only_and_leaves_only_the_target(tmp_path):
    import torch

    target = tmp_path / "ckpt" / "model.pt"
    state = {"w": torch.arange(6.0).reshape(2, 3), "step": 7}
    assert atomic_torch_save(state, target) == target
    loaded = torch.load(target, weights_only=True)
    assert loaded["step"] == 7 and torch.equal(loaded["w"], state["w"])
    assert sorted(p.name for p in target.parent.iterdir()) == ["model.pt"]


def test_atomic_write_image_round_trips_and_raises_on_a_format_opencv_cannot_write(tmp_path):
    import cv2

    img = np.zeros((8, 12, 3), np.uint8)
    img[2:5, 3:9] = (10, 200, 30)
    out = atomic_write_image(tmp_path / "strip.png", img)
    assert np.array_equal(cv2.imread(str(out)), img)
    with pytest.raises(RuntimeError, match="could not write the image"):
        atomic_write_image(tmp_path / "strip.notaformat", img)
    assert not (tmp_path / "strip.notaformat").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["strip.png"]  # no temporary file left behind
