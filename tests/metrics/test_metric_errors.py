"""Hand-computed per-instance errors: every branch of the symmetry rule, 0° and 180°, clipping."""

import math

import numpy as np
import pytest
import torch

from rfmpose.categories import CATEGORIES
from rfmpose.metrics.errors import (
    pose_errors,
    rotation_error_deg,
    symmetric_mask,
    thresholds_key,
    thresholds_label,
    translation_error_cm,
)

BOTTLE, BOWL, CAMERA, CAN, LAPTOP, MUG = range(6)


def rot_x(deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def test_symmetric_mask_every_class_and_flag():
    cats = np.array([BOTTLE, BOWL, CAMERA, CAN, LAPTOP, MUG, MUG])
    flags = np.array([True, False, False, True, False, True, False])
    got = symmetric_mask(cats, flags).tolist()
    assert got == [True, True, False, True, False, False, True]
    # names work as well as indices
    assert symmetric_mask(np.array(["mug", "camera"]), np.array([False, False])).tolist() == [
        True,
        False,
    ]
    assert CATEGORIES[MUG] == "mug"


@pytest.mark.parametrize("cat", [CAMERA, LAPTOP])
def test_asymmetric_class_rotation_about_y_counts(cat):
    # 30° about y is fully counted for a non-symmetric class...
    got = rotation_error_deg(rot_y(30), np.eye(3), cat, True)
    assert abs(got - 30.0) < 1e-6


@pytest.mark.parametrize("cat", [BOTTLE, BOWL, CAN])
def test_symmetric_class_ignores_rotation_about_y(cat):
    # ...and ignored for a y-symmetric one, whatever the handle flag says.
    for flag in (True, False):
        assert abs(rotation_error_deg(rot_y(30), np.eye(3), cat, flag)) < 1e-6
    # A tilt of the y axis counts: 20° about x moves y by 20°.
    assert abs(rotation_error_deg(rot_x(20) @ rot_y(70), np.eye(3), cat, True) - 20.0) < 1e-6


def test_mug_flag_both_ways():
    pred = rot_x(20) @ rot_y(70)
    # Handle visible: geodesic. The relative rotation Rx(20)Ry(70) has
    # cos θ = (tr − 1)/2 with tr = cos70 + cos20 + cos20·cos70 (hand-expanded).
    c20, c70 = math.cos(math.radians(20)), math.cos(math.radians(70))
    expected = math.degrees(math.acos((c70 + c20 + c20 * c70 - 1) / 2))
    assert abs(rotation_error_deg(pred, np.eye(3), MUG, True) - expected) < 1e-6
    # Handle hidden: y-axis angle only.
    assert abs(rotation_error_deg(pred, np.eye(3), MUG, False) - 20.0) < 1e-6


def test_ground_truth_flag_decides_in_a_batch():
    pred = np.stack([rot_y(45)] * 4)
    gt = np.stack([np.eye(3)] * 4)
    got = rotation_error_deg(pred, gt, np.array([MUG, MUG, CAN, CAMERA]),
                             np.array([True, False, True, False]))
    np.testing.assert_allclose(got, [45.0, 0.0, 0.0, 45.0], atol=1e-6)


def test_angle_near_zero_and_exactly_zero():
    assert rotation_error_deg(np.eye(3), np.eye(3), CAMERA, True) == 0.0
    got = rotation_error_deg(rot_x(0.01), np.eye(3), CAMERA, True)
    assert abs(got - 0.01) < 1e-6


def test_angle_near_and_at_180():
    assert abs(rotation_error_deg(rot_x(180), np.eye(3), LAPTOP, True) - 180.0) < 1e-6
    assert abs(rotation_error_deg(rot_x(179.5), np.eye(3), LAPTOP, True) - 179.5) < 1e-6
    # Upside-down bottle: y axes opposite, 180° in the symmetric form too.
    assert abs(rotation_error_deg(rot_x(180), np.eye(3), BOTTLE, True) - 180.0) < 1e-6
    assert abs(rotation_error_deg(rot_x(179.5), np.eye(3), BOTTLE, True) - 179.5) < 1e-6


def test_arccos_is_clipped():
    # A slightly non-orthogonal block: after scale removal its trace exceeds 3, so
    # (tr − 1)/2 > 1 and an unclipped arccos would be NaN.
    d = 1e-4
    m = np.array([[1.0, d, 0.0], [d, 1.0, 0.0], [0.0, 0.0, 1.0]])
    m_unit = m / np.cbrt(np.linalg.det(m))
    assert (np.trace(m_unit) - 1) / 2 > 1.0  # the premise of the test
    with np.errstate(invalid="ignore"):
        assert np.isnan(np.degrees(np.arccos((np.trace(m_unit) - 1) / 2)))
    got = rotation_error_deg(m, np.eye(3), CAMERA, True)
    assert np.isfinite(got) and got == 0.0


def test_scale_is_removed_first():
    # A scaled sR block (s = 0.3) has the error of R.
    got = rotation_error_deg(0.3 * rot_y(40), np.eye(3), CAMERA, True)
    assert abs(got - 40.0) < 1e-6


def test_translation_cm_and_numpy_torch_parity():
    t_pred = np.array([[0.01, 0.02, 0.3], [0.0, 0.0, 0.0]])
    t_gt = np.array([[0.01, 0.02, 0.33], [0.03, 0.04, 0.0]])
    np.testing.assert_allclose(translation_error_cm(t_pred, t_gt), [3.0, 5.0], atol=1e-9)
    torch_out = translation_error_cm(torch.tensor(t_pred), torch.tensor(t_gt))
    assert isinstance(torch_out, torch.Tensor)
    np.testing.assert_allclose(torch_out.numpy(), [3.0, 5.0], atol=1e-9)
    r, t = pose_errors(torch.tensor(rot_y(30))[None], torch.tensor(t_pred[:1]),
                       torch.eye(3, dtype=torch.float64)[None], torch.tensor(t_gt[:1]),
                       torch.tensor([CAMERA]), torch.tensor([True]))
    assert isinstance(r, torch.Tensor)
    assert abs(float(r[0]) - 30.0) < 1e-6 and abs(float(t[0]) - 3.0) < 1e-9


def test_threshold_names():
    assert thresholds_key(5, 2) == "5deg2cm"
    assert thresholds_key(10.0, 0.5) == "10deg0.5cm"
    assert thresholds_label(10, 5) == "10°5cm"
