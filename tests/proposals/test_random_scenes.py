from __future__ import annotations

import numpy as np

from viola_envs.random_scenes import RandomSceneGenerator, SceneConfig, boxes_from_instances


def test_boxes_from_instances_hand_made_mask():
    inst = np.zeros((10, 12), dtype=np.int32)
    inst[2:5, 3:7] = 1  # 12 pixels
    inst[8, 0] = 2  # 1 pixel: below min_pixels
    boxes = boxes_from_instances(inst, min_pixels=4)
    np.testing.assert_array_equal(boxes, np.array([[3, 2, 7, 5]], dtype=np.float32))


def test_random_scenes_render_with_boxes():
    cfg = SceneConfig(image_size=48, objects_per_build=4, frames_per_build=2, min_box_pixels=4)
    gen = RandomSceneGenerator(seed=0, config=cfg)
    try:
        frames = [gen.sample() for _ in range(3)]  # crosses one model rebuild
    finally:
        gen.close()
    for img, boxes in frames:
        assert img.shape == (48, 48, 3) and img.dtype == np.uint8
        assert boxes.ndim == 2 and boxes.shape[1] == 4 and len(boxes) >= 1
        assert (
            (boxes[:, :2] >= 0).all() and (boxes[:, 2:] <= 48).all() and (boxes[:, 2:] > boxes[:, :2]).all()
        )
    assert not np.array_equal(frames[0][0], frames[1][0])


def test_small_object_set_is_small_and_off_by_default():
    from viola_envs.random_scenes import SMALL_KINDS, random_object, small_object

    rng = np.random.default_rng(0)
    for kind in SMALL_KINDS:
        obj = small_object(kind, f"s_{kind}", rng)
        assert obj.horizontal_radius <= 0.09, kind  # at most ~25 px across at the tasks' camera distance
    small = [random_object(f"a{i}", np.random.default_rng(i), small_frac=1.0) for i in range(20)]
    mixed = [random_object(f"b{i}", np.random.default_rng(i)) for i in range(20)]
    assert np.median([o.horizontal_radius for o in small]) < np.median([o.horizontal_radius for o in mixed])
    # small_frac 0 (the default) leaves the original random stream alone: same draws as before the option
    a, b = np.random.default_rng(5), np.random.default_rng(5)
    random_object("c", a)
    random_object("d", b, small_frac=0.0)
    assert a.random() == b.random()
