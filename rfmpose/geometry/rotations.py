"""Rotation utilities shared by every part of rfmpose.

All functions are batched over leading dimensions, differentiable, and work for float32 and
float64 on any device. Quaternions are unit quaternions in ``(x, y, z, w)`` order, the
convention of roma and scipy (use :func:`quat_wxyz_to_xyzw` for Omni6DPose's order).
Conversions delegate to `roma <https://naver.github.io/roma/>`_, which is small, batched and
well tested; what roma does not have (symmetry-aware errors, Markley averaging with sign
invariance and weights) is written here.

Bad input fails loudly or stays visibly bad: a tensor of the wrong shape or a non-floating dtype
raises ``ValueError`` naming the function, the argument and the expected shape; a finite input
always gives finite, valid rotations (degenerate 6D vectors and zero quaternions included); a
NaN or Inf input gives NaN in the affected batch elements, never a valid-looking rotation.
"""

from __future__ import annotations

import math

import roma
import torch
from torch import Tensor

_EPS = 1e-8


def check_tensor(fn: str, name: str, x: Tensor, tail: tuple[int, ...]) -> None:
    """Raise ``ValueError`` unless ``x`` is a floating tensor of shape ``(..., *tail)``.

    Args:
        fn: The calling function, named in the message.
        name: The argument, named in the message.
        x: The value to check.
        tail: Required trailing dimensions.
    """
    want = "(..., " + ", ".join(str(d) for d in tail) + ")"
    if not isinstance(x, Tensor):
        raise ValueError(f"{fn}: {name} is a {type(x).__name__}; expected a floating torch tensor {want}")
    if x.ndim < len(tail) or tuple(x.shape[x.ndim - len(tail):]) != tuple(tail):
        raise ValueError(f"{fn}: {name} has shape {tuple(x.shape)}; expected {want}")
    if not x.is_floating_point():
        raise ValueError(f"{fn}: {name} has dtype {x.dtype}; expected a floating-point tensor {want}")


def _check_broadcast(fn: str, **shapes: tuple[int, ...]) -> None:
    try:
        torch.broadcast_shapes(*shapes.values())
    except RuntimeError:
        listed = ", ".join(f"{k} {tuple(v)}" for k, v in shapes.items())
        raise ValueError(f"{fn}: batch shapes do not broadcast: {listed}") from None


def _unscaled(x: Tensor) -> Tensor:
    """``x`` divided by its largest magnitude over the last dimension (zero rows unchanged).

    Normalising functions are invariant to that scale; dividing first keeps norms of huge
    inputs from overflowing and of tiny ones from underflowing. The scale is detached: the
    gradient of a scale-invariant function is the same either way.
    """
    scale = x.detach().abs().amax(dim=-1, keepdim=True)
    return x / torch.where(scale > 0, scale, torch.ones_like(scale))


def rot6d_to_matrix(x: Tensor) -> Tensor:
    """Rotation matrices from the 6D representation (first two columns, Gram–Schmidt).

    Degenerate vectors still give rotations: a zero first column is taken as the x axis, and a
    second column parallel to the first (or zero) is replaced by the axis least aligned with it.

    Args:
        x: ``(..., 6)``, the first column of R followed by the second.

    Returns:
        ``(..., 3, 3)`` rotation matrices whose first column is ``x[..., :3]`` normalised.

    Raises:
        ValueError: ``x`` is not a floating tensor ``(..., 6)``.
    """
    check_tensor("rot6d_to_matrix", "x", x, (6,))
    x = _unscaled(x)
    a, b = x[..., 0:3], x[..., 3:6]
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    # ``norm <= eps`` is False for NaN, so a NaN input stays NaN instead of becoming an axis.
    a = torch.where(a.norm(dim=-1, keepdim=True) <= _EPS, eye[0].expand_as(a), a)
    a_hat = a / a.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b_perp = b - (a_hat * b).sum(-1, keepdim=True) * a_hat
    # Projected twice: for b nearly parallel to a, one projection in float32 leaves a component
    # along a of ~1e-7·|b|/|b_perp|, which the normalisation turns into a visibly skewed frame.
    b_perp = b_perp - (a_hat * b_perp).sum(-1, keepdim=True) * a_hat
    least_aligned = eye[a_hat.detach().abs().argmin(dim=-1)]
    b = torch.where(b_perp.norm(dim=-1, keepdim=True) <= _EPS, least_aligned, b_perp)
    cols = torch.stack([a, b], dim=-1)
    return roma.special_gramschmidt(cols, epsilon=_EPS)


def matrix_to_rot6d(rot: Tensor) -> Tensor:
    """The 6D representation ``[r1, r2]`` (first two columns) of rotation matrices ``(..., 3, 3)``."""
    check_tensor("matrix_to_rot6d", "rot", rot, (3, 3))
    return torch.cat([rot[..., :, 0], rot[..., :, 1]], dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices from quaternions ``(..., 4)`` in xyzw order (normalised first; a zero
    quaternion is the identity)."""
    check_tensor("quat_to_matrix", "q", q, (4,))
    q = _unscaled(q)
    norm = q.norm(dim=-1, keepdim=True)
    identity = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=q.dtype, device=q.device).expand_as(q)
    q = torch.where(norm <= _EPS, identity, q / norm.clamp_min(_EPS))
    return roma.unitquat_to_rotmat(q)


def matrix_to_quat(rot: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` in xyzw order from rotation matrices ``(..., 3, 3)``."""
    check_tensor("matrix_to_quat", "rot", rot, (3, 3))
    return roma.rotmat_to_unitquat(rot)


def quat_wxyz_to_xyzw(q: Tensor) -> Tensor:
    """Reorder quaternions from wxyz to xyzw."""
    return roma.quat_wxyz_to_xyzw(q)


def axis_angle_to_matrix(rotvec: Tensor) -> Tensor:
    """Rotation matrices from rotation vectors ``(..., 3)`` (axis × angle in radians)."""
    check_tensor("axis_angle_to_matrix", "rotvec", rotvec, (3,))
    return roma.rotvec_to_rotmat(rotvec)


def matrix_to_axis_angle(rot: Tensor) -> Tensor:
    """Rotation vectors ``(..., 3)`` from rotation matrices."""
    check_tensor("matrix_to_axis_angle", "rot", rot, (3, 3))
    return roma.rotmat_to_rotvec(rot)


def random_rotation(
    *shape: int,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Rotations drawn uniformly (Haar measure) on SO(3), shape ``(*shape, 3, 3)``.

    Args:
        *shape: Batch shape.
        dtype: Floating dtype.
        device: Device.
        generator: Optional torch generator for reproducibility.
    """
    q = torch.randn(*shape, 4, dtype=dtype, device=device, generator=generator)
    return quat_to_matrix(q)


def remove_scale(srot: Tensor) -> tuple[Tensor, Tensor]:
    """Split a scaled rotation ``s·R`` into ``R`` and ``s`` (``s = cbrt(det(sR))``), as NOCS does."""
    check_tensor("remove_scale", "srot", srot, (3, 3))
    scale = torch.linalg.det(srot).abs().clamp_min(_EPS) ** (1.0 / 3.0)
    return srot / scale[..., None, None], scale


def project_to_so3(mat: Tensor) -> Tensor:
    """The nearest rotation (in Frobenius norm) to each ``(..., 3, 3)`` matrix."""
    check_tensor("project_to_so3", "mat", mat, (3, 3))
    # The projection is invariant to a positive scale: divide by the largest entry first, so
    # that the SVD of a huge matrix does not overflow.
    scale = mat.detach().abs().amax(dim=(-2, -1), keepdim=True)
    mat = mat / torch.where(scale > 0, scale, torch.ones_like(scale))
    # A non-finite matrix can make the SVD fail for the whole batch: project the identity
    # there and answer NaN.
    ok = torch.isfinite(mat).all(dim=-1).all(dim=-1)[..., None, None]
    eye = torch.eye(3, dtype=mat.dtype, device=mat.device)
    rot = roma.special_procrustes(torch.where(ok, mat, eye))
    return torch.where(ok, rot, torch.full_like(rot, float("nan")))


def _safe_acos(cos: Tensor) -> Tensor:
    # Clip before arccos, or rounding past ±1 turns into NaN.
    return torch.acos(cos.clamp(-1.0, 1.0))


def _check_pair(fn: str, rot_a: Tensor, rot_b: Tensor) -> None:
    check_tensor(fn, "rot_a", rot_a, (3, 3))
    check_tensor(fn, "rot_b", rot_b, (3, 3))
    _check_broadcast(fn, rot_a=rot_a.shape[:-2], rot_b=rot_b.shape[:-2])


def geodesic_angle(rot_a: Tensor, rot_b: Tensor) -> Tensor:
    """Angle in radians of the relative rotation ``rot_a · rot_bᵀ``, in ``[0, π]``.

    Uses ``arccos((tr − 1)/2)`` clipped to ``[−1, 1]``, as the NOCS evaluation code does. Its
    gradient is unbounded at 0 and π; use :func:`geodesic_angle_stable` to train on it.
    """
    _check_pair("geodesic_angle", rot_a, rot_b)
    trace = torch.einsum("...ij,...ij->...", rot_a, rot_b)
    return _safe_acos((trace - 1.0) / 2.0)


def geodesic_angle_stable(rot_a: Tensor, rot_b: Tensor) -> Tensor:
    """Same angle as :func:`geodesic_angle`, computed with atan2 (accurate near 0 and π)."""
    _check_pair("geodesic_angle_stable", rot_a, rot_b)
    return roma.rotmat_geodesic_distance(rot_a, rot_b)


def y_axis_angle(rot_a: Tensor, rot_b: Tensor) -> Tensor:
    """Angle in radians between the object y axes of two rotations, in ``[0, π]``.

    This is the NOCS rotation error of y-symmetric objects (bottle, bowl, can, mug with hidden
    handle): it ignores any rotation about the object's own y axis.
    """
    _check_pair("y_axis_angle", rot_a, rot_b)
    ya = rot_a[..., :, 1]
    yb = rot_b[..., :, 1]
    cos = (ya * yb).sum(-1) / (ya.norm(dim=-1) * yb.norm(dim=-1)).clamp_min(_EPS)
    return _safe_acos(cos)


def rotation_error(rot_pred: Tensor, rot_gt: Tensor, symmetric: Tensor | bool) -> Tensor:
    """Symmetry-aware rotation error in radians.

    Args:
        rot_pred: ``(..., 3, 3)`` predicted rotations.
        rot_gt: ``(..., 3, 3)`` ground-truth rotations.
        symmetric: bool or bool tensor broadcastable to the batch shape: where True the
            y-axis angle is used, elsewhere the geodesic angle.
    """
    geo = geodesic_angle(rot_pred, rot_gt)
    if isinstance(symmetric, bool):
        return y_axis_angle(rot_pred, rot_gt) if symmetric else geo
    sym = torch.as_tensor(symmetric, device=geo.device).bool()
    return torch.where(sym, y_axis_angle(rot_pred, rot_gt), geo)


def rotation_about_y(angle: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` about the y axis by ``angle`` radians."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    rows = [
        torch.stack([c, zero, s], -1),
        torch.stack([zero, one, zero], -1),
        torch.stack([-s, zero, c], -1),
    ]
    return torch.stack(rows, -2)


def markley_average(quats: Tensor, weights: Tensor | None = None) -> Tensor:
    """Markley's weighted average of unit quaternions.

    The average is the eigenvector of ``Σ w_k q_k q_kᵀ`` with the largest eigenvalue, which is
    invariant to the sign of every ``q_k`` (q and −q are the same rotation). The sign of the
    result is fixed so that its largest-magnitude component is positive.

    Args:
        quats: ``(..., K, 4)`` quaternions (normalised here), K ≥ 1.
        weights: Optional non-negative weights broadcastable to ``(..., K)``; zero weights drop
            candidates.

    Returns:
        ``(..., 4)`` unit quaternions; NaN where there is nothing to average (every weight or
        quaternion zero) or an input is NaN/Inf.

    Raises:
        ValueError: Wrong shapes or dtypes, or K = 0.
    """
    check_tensor("markley_average", "quats", quats, (4,))
    if quats.ndim < 2 or quats.shape[-2] == 0:
        raise ValueError(f"markley_average: quats has shape {tuple(quats.shape)}; expected (..., K, 4) "
                         f"with K >= 1 quaternions to average")
    q = _unscaled(quats)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    if weights is None:
        weights = torch.ones(q.shape[:-1], dtype=q.dtype, device=q.device)
    elif not isinstance(weights, Tensor):
        raise ValueError(f"markley_average: weights is a {type(weights).__name__}; expected a tensor (..., K)")
    else:
        _check_broadcast("markley_average", weights=weights.shape, quats=q.shape[:-1])
        if torch.broadcast_shapes(weights.shape, q.shape[:-1]) != q.shape[:-1]:
            raise ValueError(f"markley_average: weights has shape {tuple(weights.shape)}; expected "
                             f"{tuple(q.shape[:-1])} (one per quaternion)")
    m = torch.einsum("...k,...ki,...kj->...ij", weights.to(q.dtype), q, q)
    # A NaN/Inf matrix makes eigh fail for the whole batch, and a zero one has no dominant
    # eigenvector: solve those on the identity and answer NaN for them.
    ok = torch.isfinite(m).all(dim=-1).all(dim=-1) & (m.diagonal(dim1=-2, dim2=-1).sum(-1) > 0)
    eye = torch.eye(4, dtype=m.dtype, device=m.device)
    m = torch.where(ok[..., None, None], m, eye)
    # eigh on a 4x4 symmetric matrix; float64 keeps near-degenerate cases accurate.
    _, vecs = torch.linalg.eigh(m.double())
    avg = vecs[..., :, -1].to(q.dtype)
    pivot = avg.abs().argmax(dim=-1, keepdim=True)
    sign = torch.sign(torch.gather(avg, -1, pivot))
    avg = avg * torch.where(sign == 0, torch.ones_like(sign), sign)
    return torch.where(ok[..., None], avg, torch.full_like(avg, float("nan")))


def average_rotations(rots: Tensor, weights: Tensor | None = None) -> Tensor:
    """Markley average of rotation matrices ``(..., K, 3, 3)`` → ``(..., 3, 3)`` (see
    :func:`markley_average` for weights, NaN and errors)."""
    check_tensor("average_rotations", "rots", rots, (3, 3))
    return quat_to_matrix(markley_average(matrix_to_quat(rots), weights))


def perturb_rotation(
    rot: Tensor, angle_deg_std: float, generator: torch.Generator | None = None
) -> Tensor:
    """Rotate ``rot`` by ``|N(0,1)|·angle_deg_std`` degrees about a uniformly random axis.

    This is CAPTRA's initial-pose perturbation for tracking.
    """
    batch = rot.shape[:-2]
    axis = torch.randn(*batch, 3, dtype=rot.dtype, generator=generator).to(rot.device)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    angle = torch.randn(*batch, 1, dtype=rot.dtype, generator=generator).abs().to(rot.device)
    delta = axis_angle_to_matrix(axis * angle * math.radians(angle_deg_std))
    return delta @ rot
