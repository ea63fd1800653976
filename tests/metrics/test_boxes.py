"""3D IoU in CATRE's corrected form, hand-computed."""

import math

import torch

from rfmpose.geometry.boxes import box_corners, camera_aabb, iou_3d
from rfmpose.geometry.rotations import rotation_about_y

D = torch.float64
I3 = torch.eye(3, dtype=D)
ZERO = torch.zeros(3, dtype=D)


def rot_z(deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=D)


def test_corners():
    c = box_corners(torch.tensor([2.0, 4.0, 6.0], dtype=D))
    assert c.shape == (8, 3)
    assert sorted(set(c[:, 0].tolist())) == [-1.0, 1.0]
    assert sorted(set(c[:, 1].tolist())) == [-2.0, 2.0]
    assert sorted(set(c[:, 2].tolist())) == [-3.0, 3.0]


def test_identical_boxes():
    size = torch.tensor([0.1, 0.2, 0.3], dtype=D)
    t = torch.tensor([0.1, -0.2, 0.8], dtype=D)
    assert abs(float(iou_3d(I3, t, size, I3, t, size)) - 1.0) < 1e-6


def test_offset_boxes():
    # Unit cubes offset by 0.5 along x: intersection 0.5, union 1.5.
    one = torch.ones(3, dtype=D)
    got = iou_3d(I3, torch.tensor([0.5, 0, 0], dtype=D), one, I3, ZERO, one)
    assert abs(float(got) - 1.0 / 3.0) < 1e-6
    # Offset 0.5 in x and y: intersection 0.25, union 1.75.
    got = iou_3d(I3, torch.tensor([0.5, 0.5, 0], dtype=D), one, I3, ZERO, one)
    assert abs(float(got) - 0.25 / 1.75) < 1e-6
    # Disjoint: 0.
    assert float(iou_3d(I3, torch.tensor([2.0, 0, 0], dtype=D), one, I3, ZERO, one)) == 0.0


def test_camera_frame_axis_aligned_box_of_rotated_cube():
    # The fix: the axis-aligned camera box around a unit cube turned 45° about z is
    # √2 × √2 × 1; it contains the unit cube, so IoU = 1 / 2.
    one = torch.ones(3, dtype=D)
    lo, hi = camera_aabb(rot_z(45), ZERO, one)
    assert torch.allclose(hi - lo, torch.tensor([math.sqrt(2), math.sqrt(2), 1.0], dtype=D))
    assert abs(float(iou_3d(rot_z(45), ZERO, one, I3, ZERO, one)) - 0.5) < 1e-6


def test_symmetric_rotation_about_y():
    size = torch.tensor([1.0, 2.0, 3.0], dtype=D)
    pred = rotation_about_y(torch.tensor(math.pi / 2, dtype=D))
    # Not symmetric: boxes 3×2×1 and 1×2×3 overlap in 1×2×1 = 2; union 6 + 6 − 2 = 10.
    assert abs(float(iou_3d(pred, ZERO, size, I3, ZERO, size, symmetric=False)) - 0.2) < 1e-6
    # Symmetric: some rotation k·18° about y undoes the 90° turn (k = 5 or 15): IoU 1.
    assert abs(float(iou_3d(pred, ZERO, size, I3, ZERO, size, symmetric=True)) - 1.0) < 1e-6
    # A 9° turn is not on the 18° grid: the best is at 0° or 18°, below 1.
    pred9 = rotation_about_y(torch.tensor(math.radians(9), dtype=D))
    assert float(iou_3d(pred9, ZERO, size, I3, ZERO, size, symmetric=True)) < 1.0 - 1e-3
    # Batched, with a per-item flag.
    got = iou_3d(torch.stack([pred, pred]), torch.zeros(2, 3, dtype=D), size.expand(2, 3),
                 torch.stack([I3, I3]), torch.zeros(2, 3, dtype=D), size.expand(2, 3),
                 symmetric=torch.tensor([True, False]))
    assert torch.allclose(got, torch.tensor([1.0, 0.2], dtype=D), atol=1e-6)
