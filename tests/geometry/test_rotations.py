"""Property tests of the rotation core."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation as ScipyRotation

from rfmpose.geometry import rotations as rot

SETTINGS = settings(max_examples=40, deadline=None)
DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 1e-5, torch.float64: 1e-10}


def _rotations(seed: int, n: int, dtype=torch.float64) -> torch.Tensor:
    return rot.random_rotation(n, dtype=dtype, generator=torch.Generator().manual_seed(seed))


seeds = st.integers(0, 2**31 - 1)


@SETTINGS
@given(seeds, st.sampled_from(DTYPES))
def test_rot6d_round_trip(seed, dtype):
    R = _rotations(seed, 8, dtype)
    back = rot.rot6d_to_matrix(rot.matrix_to_rot6d(R))
    assert back.dtype == dtype
    assert torch.allclose(back, R, atol=TOL[dtype] * 10)


@SETTINGS
@given(seeds, st.sampled_from(DTYPES))
def test_rot6d_of_any_vector_is_a_rotation(seed, dtype):
    x = torch.randn(16, 6, dtype=dtype, generator=torch.Generator().manual_seed(seed))
    R = rot.rot6d_to_matrix(x)
    eye = torch.eye(3, dtype=dtype).expand(16, 3, 3)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=TOL[dtype] * 10)
    assert torch.allclose(torch.linalg.det(R), torch.ones(16, dtype=dtype), atol=TOL[dtype] * 10)
    # Gram–Schmidt keeps the direction of the first column.
    first = x[:, :3] / x[:, :3].norm(dim=-1, keepdim=True)
    assert torch.allclose(R[:, :, 0], first, atol=TOL[dtype] * 10)


@SETTINGS
@given(seeds)
def test_quaternion_round_trip_and_scipy_convention(seed):
    R = _rotations(seed, 8)
    q = rot.matrix_to_quat(R)
    assert torch.allclose(rot.quat_to_matrix(q), R, atol=1e-10)
    ref = ScipyRotation.from_matrix(R.numpy()).as_quat()  # scipy is xyzw too
    same = np.minimum(np.abs(ref - q.numpy()).max(-1), np.abs(ref + q.numpy()).max(-1))
    assert same.max() < 1e-9


@SETTINGS
@given(seeds)
def test_axis_angle_round_trip(seed):
    R = _rotations(seed, 8)
    assert torch.allclose(rot.axis_angle_to_matrix(rot.matrix_to_axis_angle(R)), R, atol=1e-9)


@SETTINGS
@given(seeds, st.floats(0.0, math.pi - 1e-3))
def test_geodesic_equals_angle_of_relative_rotation(seed, angle):
    R = _rotations(seed, 4)
    axis = torch.randn(4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed + 1))
    axis = axis / axis.norm(dim=-1, keepdim=True)
    delta = rot.axis_angle_to_matrix(axis * angle)
    got = rot.geodesic_angle(delta @ R, R)
    assert torch.allclose(got, torch.full((4,), angle, dtype=torch.float64), atol=1e-6)
    stable = rot.geodesic_angle_stable(delta @ R, R)
    assert torch.allclose(stable, torch.full((4,), angle, dtype=torch.float64), atol=1e-9)


def test_geodesic_near_zero_and_pi_is_finite():
    R = torch.eye(3, dtype=torch.float64)[None]
    # Rounding can push the cosine slightly above 1: the clip keeps it finite.
    scaled = R * (1 + 1e-12)
    assert torch.isfinite(rot.geodesic_angle(scaled, R)).all()
    flip = rot.axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.pi]], dtype=torch.float64))
    assert torch.allclose(rot.geodesic_angle(flip, R), torch.tensor([math.pi], dtype=torch.float64))


@SETTINGS
@given(seeds, st.floats(-math.pi, math.pi))
def test_symmetric_error_invariant_to_rotation_about_y(seed, angle):
    R_pred, R_gt = _rotations(seed, 4), _rotations(seed + 7, 4)
    spin = rot.rotation_about_y(torch.full((4,), angle, dtype=torch.float64))
    a = rot.y_axis_angle(R_pred @ spin, R_gt)
    b = rot.y_axis_angle(R_pred, R_gt)
    assert torch.allclose(a, b, atol=1e-9)
    # ... and the geodesic error is not (unless the spin is trivial).
    if abs(angle) > 0.1:
        assert not torch.allclose(rot.geodesic_angle(R_pred @ spin, R_gt), rot.geodesic_angle(R_pred, R_gt))


def test_rotation_error_picks_form_per_instance():
    R_gt = torch.eye(3).expand(2, 3, 3)
    spin = rot.rotation_about_y(torch.tensor([1.0, 1.0]))
    err = rot.rotation_error(spin, R_gt, torch.tensor([True, False]))
    assert err[0].abs() < 1e-3 and torch.isclose(err[1], torch.tensor(1.0), atol=1e-5)


@SETTINGS
@given(seeds, st.integers(1, 12))
def test_markley_average_of_identical_rotations_returns_them(seed, k):
    R = _rotations(seed, 3)
    avg = rot.average_rotations(R[:, None].expand(3, k, 3, 3))
    assert torch.allclose(avg, R, atol=1e-9)


@SETTINGS
@given(seeds, st.lists(st.booleans(), min_size=6, max_size=6))
def test_markley_average_is_sign_invariant(seed, flips):
    R = _rotations(seed, 6)
    q = rot.matrix_to_quat(R)[None]
    signs = torch.tensor([-1.0 if f else 1.0 for f in flips], dtype=torch.float64)[None, :, None]
    w = torch.rand(1, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)) + 0.1
    a = rot.quat_to_matrix(rot.markley_average(q, w))
    b = rot.quat_to_matrix(rot.markley_average(q * signs, w))
    assert torch.allclose(a, b, atol=1e-9)


def test_markley_matches_scipy_mean_and_weights():
    R = _rotations(3, 10)
    ref = ScipyRotation.from_matrix(R.numpy()).mean().as_matrix()
    assert np.allclose(rot.average_rotations(R[None])[0].numpy(), ref, atol=1e-9)
    w = torch.zeros(1, 10, dtype=torch.float64)
    w[0, 4] = 1.0  # a single non-zero weight selects that rotation
    assert torch.allclose(rot.average_rotations(R[None], w)[0], R[4], atol=1e-9)


def test_markley_of_small_spread_is_near_centre():
    centre = _rotations(5, 1)
    rv = torch.randn(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 0.05
    samples = rot.axis_angle_to_matrix(rv) @ centre
    avg = rot.average_rotations(samples[None])
    assert rot.geodesic_angle(avg, centre).item() < math.radians(1.5)


@pytest.mark.parametrize("dtype", DTYPES)
def test_gradients_flow_through_conversions(dtype):
    x = torch.randn(4, 6, dtype=dtype, requires_grad=True)
    target = _rotations(0, 4, dtype)
    loss = rot.geodesic_angle_stable(rot.rot6d_to_matrix(x), target).sum()
    loss.backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_remove_scale():
    R = _rotations(2, 3)
    s = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    back, scale = rot.remove_scale(R * s[:, None, None])
    assert torch.allclose(back, R) and torch.allclose(scale, s)


def test_perturbation_has_the_requested_spread():
    g = torch.Generator().manual_seed(0)
    R = torch.eye(3, dtype=torch.float64).expand(4000, 3, 3)
    angles = torch.rad2deg(rot.geodesic_angle(rot.perturb_rotation(R, 5.0, generator=g), R))
    # |N(0,1)|·5°: mean 5·sqrt(2/π) ≈ 3.99°
    assert abs(angles.mean().item() - 5 * math.sqrt(2 / math.pi)) < 0.2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.gpu
def test_cuda_same_as_cpu():
    R = _rotations(0, 8)
    assert torch.allclose(rot.average_rotations(R[None].cuda()).cpu(), rot.average_rotations(R[None]))


def test_rot6d_of_nearly_parallel_columns_is_still_orthonormal_in_float32():
    """The falsifying example hypothesis found: the second column almost along the first."""
    x = torch.tensor([[1.5620e-03, 2.4794e-03, 8.1451e+00, 8.7600e-06, 2.2921e-06, 8.4469e-03]])
    R = rot.rot6d_to_matrix(x)
    err = (R[0].T.double() @ R[0].double() - torch.eye(3, dtype=torch.float64)).abs().max()
    assert err < 1e-5, f"orthonormality error {err:.2e}"
    assert torch.allclose(R[0, :, 0], x[0, :3] / x[0, :3].norm(), atol=1e-6)
