"""Instances cut from an instance-id map in one pass give the whole image's boxes, pixel counts
and clouds (in the same order), for any id dtype and ids absent or at the image border."""

from __future__ import annotations

import numpy as np
import pytest

from rfmpose.data.camera import REAL_INTRINSICS, backproject
from rfmpose.data.crops import instance_boxes, instance_cloud, mask_box


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int32, np.int64])
@pytest.mark.parametrize("seed", range(4))
def test_one_pass_boxes_and_clouds_are_the_whole_image_ones(dtype, seed):
    rng = np.random.default_rng(seed)
    h, w = 48, 64
    ids = np.array([0, 1, 2, 7, 255])
    mask = ids[rng.integers(0, len(ids), (h, w))].astype(dtype)
    mask[: h // 2] = 255  # background rows; ids touch every border below
    depth = rng.integers(0, 3000, (h, w)).astype(np.uint16)
    depth[rng.uniform(size=(h, w)) < 0.2] = 0
    wanted = [1, 2, 7, 9]  # 9 is absent
    boxes = instance_boxes(mask, wanted)
    assert sorted(boxes) == wanted
    for i in wanted:
        box, pixels = boxes[i]
        sel = mask == i
        assert pixels == int(sel.sum())
        np.testing.assert_array_equal(box, mask_box(sel))
        np.testing.assert_array_equal(instance_cloud(depth, mask, i, box, REAL_INTRINSICS),
                                      backproject(depth, sel, REAL_INTRINSICS))
    assert boxes[9][1] == 0 and not boxes[9][0].any()
