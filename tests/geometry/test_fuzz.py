"""Fuzzing the geometry core with hostile tensors: random shapes, dtypes, magnitudes and NaNs.

The contract (``rfmpose.geometry.rotations``' module docstring): a wrong shape or dtype raises
``ValueError`` naming the function; a finite input gives finite, valid results; a NaN/Inf input
gives NaN in the affected batch element, never a valid-looking rotation (3D IoU: 0, "overlaps
nothing"). Never a raw ``RuntimeError``/``IndexError``.
"""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rfmpose.geometry import boxes
from rfmpose.geometry import rotations as rot

FUZZ = settings(max_examples=50, deadline=None)

batch_shapes = st.lists(st.integers(0, 3), min_size=0, max_size=2).map(tuple)
float_dtypes = st.sampled_from([torch.float32, torch.float64])


def _values(shape, dtype, magnitude, seed):
    """Finite values of every scale up to ``magnitude``, with exact zeros mixed in."""
    rng = np.random.default_rng(seed)
    exponent = rng.uniform(-6, math.log10(magnitude), size=shape)
    values = np.sign(rng.normal(size=shape)) * 10.0 ** exponent * (rng.random(shape) > 0.1)
    return torch.as_tensor(values, dtype=dtype)


def _is_rotation(R, dtype):
    tol = 1e-4 if dtype == torch.float32 else 1e-8
    R = R.double()
    eye = torch.eye(3, dtype=torch.float64).expand(R.shape)
    return (torch.isfinite(R).all() and torch.allclose(R.transpose(-1, -2) @ R, eye, atol=tol)
            and torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=torch.float64), atol=tol))


#: name → (function, input tail, largest magnitude fuzzed). Axis-angle stops at 1e6 rad: beyond
#: ~1e18 roma squares the angle into Inf, and no rotation vector of that size is meaningful.
TO_MATRIX = {
    "rot6d_to_matrix": (rot.rot6d_to_matrix, (6,), 1e30),
    "quat_to_matrix": (rot.quat_to_matrix, (4,), 1e30),
    "axis_angle_to_matrix": (rot.axis_angle_to_matrix, (3,), 1e6),
    "project_to_so3": (rot.project_to_so3, (3, 3), 1e30),
}


@FUZZ
@given(st.sampled_from(sorted(TO_MATRIX)), batch_shapes, float_dtypes, st.integers(0, 2**31 - 1))
def test_any_finite_input_gives_valid_rotations(name, batch, dtype, seed):
    fn, tail, magnitude = TO_MATRIX[name]
    x = _values(batch + tail, dtype, magnitude, seed)
    R = fn(x)
    assert R.shape == batch + (3, 3) and R.dtype == dtype
    assert _is_rotation(R, dtype), name


@FUZZ
@given(st.sampled_from(sorted(TO_MATRIX)), st.integers(1, 4), float_dtypes, st.integers(0, 2**31 - 1),
       st.sampled_from([float("nan"), float("inf"), -float("inf")]))
def test_non_finite_input_never_becomes_a_valid_rotation(name, n, dtype, seed, bad):
    fn, tail, _ = TO_MATRIX[name]
    x = _values((n,) + tail, dtype, 10.0, seed)
    rng = np.random.default_rng(seed)
    row = int(rng.integers(n))
    x.view(n, -1)[row, int(rng.integers(x[0].numel()))] = bad
    R = fn(x)
    assert not torch.isfinite(R[row]).all(), f"{name}: a non-finite input came back as a finite rotation"
    others = [i for i in range(n) if i != row]
    assert _is_rotation(R[others], dtype)  # the rest of the batch is untouched


#: Every checked function, its tensor arguments' tails, and a call.
CHECKED = {
    "rot6d_to_matrix": ((6,), lambda a: rot.rot6d_to_matrix(a)),
    "matrix_to_rot6d": ((3, 3), lambda a: rot.matrix_to_rot6d(a)),
    "quat_to_matrix": ((4,), lambda a: rot.quat_to_matrix(a)),
    "matrix_to_quat": ((3, 3), lambda a: rot.matrix_to_quat(a)),
    "axis_angle_to_matrix": ((3,), lambda a: rot.axis_angle_to_matrix(a)),
    "matrix_to_axis_angle": ((3, 3), lambda a: rot.matrix_to_axis_angle(a)),
    "project_to_so3": ((3, 3), lambda a: rot.project_to_so3(a)),
    "remove_scale": ((3, 3), lambda a: rot.remove_scale(a)),
    "geodesic_angle": ((3, 3), lambda a: rot.geodesic_angle(a, a)),
    "geodesic_angle_stable": ((3, 3), lambda a: rot.geodesic_angle_stable(a, a)),
    "rotation_error": ((3, 3), lambda a: rot.rotation_error(a, a, True)),
    "average_rotations": ((3, 3), lambda a: rot.average_rotations(a[None] if a.ndim == 2 else a)),
    "markley_average": ((4,), lambda a: rot.markley_average(a[None] if a.ndim == 1 else a)),
}

tails = st.lists(st.integers(1, 5), min_size=0, max_size=3).map(tuple)
any_dtypes = st.sampled_from([torch.float32, torch.float64, torch.int64, torch.bool])


@FUZZ
@given(st.sampled_from(sorted(CHECKED)), st.lists(st.integers(1, 3), max_size=2).map(tuple), tails, any_dtypes,
       st.booleans())
def test_wrong_shapes_and_dtypes_raise_value_error(name, batch, tail, dtype, right_tail):
    want, call = CHECKED[name]
    shape = batch + (want if right_tail else tail)
    x = torch.ones(shape, dtype=dtype) if dtype == torch.bool else torch.randn(shape).to(dtype)
    valid = tuple(shape[len(shape) - len(want):]) == want and len(shape) >= len(want) and x.is_floating_point()
    if valid:
        call(x)  # no exception
        return
    with pytest.raises(ValueError, match=name.split("_stable")[0] if name != "rotation_error" else "angle"):
        call(x)


@FUZZ
@given(st.integers(1, 3), st.integers(1, 6), float_dtypes, st.integers(0, 2**31 - 1), st.booleans())
def test_markley_average_is_unit_or_nan(b, k, dtype, seed, zero_row):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, k, 4, dtype=dtype, generator=g) * 10.0 ** torch.randint(-3, 20, (b, k, 1), generator=g)
    w = torch.rand(b, k, dtype=dtype, generator=g) * (torch.rand(b, k, generator=g) > 0.3).to(dtype)
    w[:, 0] = 1.0  # every row has weight
    if zero_row:
        w[0] = 0.0  # nothing to average: NaN, not an identity out of nowhere
    avg = rot.markley_average(q, w)
    assert avg.shape == (b, 4)
    rows = range(1 if zero_row else 0, b)
    for i in rows:
        assert torch.isfinite(avg[i]).all() and abs(float(avg[i].norm()) - 1) < 1e-4
    if zero_row:
        assert torch.isnan(avg[0]).all()
    q[-1, -1, 0] = float("nan")
    poisoned = rot.markley_average(q, w)
    assert torch.isnan(poisoned[-1]).all()


def test_markley_average_of_nothing_or_with_misshapen_weights_is_an_error():
    with pytest.raises(ValueError, match="K >= 1"):
        rot.markley_average(torch.zeros(2, 0, 4))
    with pytest.raises(ValueError, match=r"weights has shape \(2, 1, 3\); expected \(2, 3\)"):
        rot.markley_average(torch.randn(2, 3, 4), torch.ones(2, 1, 3))
    with pytest.raises(ValueError, match="do not broadcast"):
        rot.markley_average(torch.randn(2, 3, 4), torch.ones(2, 4))


@FUZZ
@given(batch_shapes, float_dtypes, st.integers(0, 2**31 - 1))
def test_rotation_errors_are_angles_or_nan(batch, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    a = rot.random_rotation(*batch, dtype=dtype, generator=g)
    b = rot.random_rotation(*batch, dtype=dtype, generator=g)
    for fn in (rot.geodesic_angle, rot.geodesic_angle_stable, rot.y_axis_angle):
        angle = fn(a, b)
        assert angle.shape == batch and torch.isfinite(angle).all()
        assert (angle >= 0).all() and (angle <= math.pi + 1e-6).all()
    if a.numel():
        a.view(-1, 9)[0, 4] = float("nan")
        assert torch.isnan(rot.rotation_error(a, b, False).reshape(-1)[0])


box_batch = st.lists(st.integers(1, 3), min_size=0, max_size=2).map(tuple)


@FUZZ
@given(box_batch, float_dtypes, st.integers(0, 2**31 - 1), st.booleans(), st.integers(1, 24))
def test_iou_3d_is_in_unit_interval_and_zero_for_non_finite_boxes(batch, dtype, seed, sym, steps):
    g = torch.Generator().manual_seed(seed)
    args = [rot.random_rotation(*batch, dtype=dtype, generator=g), torch.randn(*batch, 3, dtype=dtype, generator=g) * 0.1,
            torch.rand(*batch, 3, dtype=dtype, generator=g) * 10.0 ** torch.randint(-4, 3, (1,), generator=g).to(dtype)]
    args += [rot.random_rotation(*batch, dtype=dtype, generator=g), torch.randn(*batch, 3, dtype=dtype, generator=g) * 0.1,
             torch.rand(*batch, 3, dtype=dtype, generator=g)]
    iou = boxes.iou_3d(*args, symmetric=sym, symmetry_steps=steps)
    assert iou.shape == batch and torch.isfinite(iou).all()
    assert (iou >= 0).all() and (iou <= 1 + 1e-6).all()
    which = int(torch.randint(0, 6, (1,), generator=g))
    args[which] = args[which].clone()
    args[which].reshape(-1)[0] = float("nan")
    assert float(boxes.iou_3d(*args, symmetric=sym, symmetry_steps=steps).reshape(-1)[0]) == 0.0


@pytest.mark.parametrize("bad, message", [
    (lambda e, z, o: boxes.iou_3d(e, torch.zeros(2), o, e, z, o), r"trans_pred has shape \(2,\)"),
    (lambda e, z, o: boxes.iou_3d(e.expand(2, 3, 3), z.expand(3, 3), o, e, z, o), "batch shapes do not broadcast"),
    (lambda e, z, o: boxes.iou_3d(e, z, o.long(), e, z, o), "size_pred has dtype torch.int64"),
    (lambda e, z, o: boxes.iou_3d(e, z, o, e, z, o, symmetric=True, symmetry_steps=0), "symmetry_steps=0"),
    (lambda e, z, o: boxes.iou_3d(e.numpy(), z, o, e, z, o), "rot_pred is a ndarray"),
])
def test_iou_3d_wrong_inputs_name_the_argument(bad, message):
    with pytest.raises(ValueError, match=message):
        bad(torch.eye(3), torch.zeros(3), torch.ones(3))
