"""Rotation utilities shared by every part of rfmpose.

All functions are batched over leading dimensions, differentiable, and work for float32 and
float64 on any device. Quaternions are unit quaternions in ``(x, y, z, w)`` order, the
convention of roma and scipy (use :func:`quat_wxyz_to_xyzw` for Omni6DPose's order).
Conversions delegate to `roma <https://naver.github.io/roma/>`_, which is small, batched and
well tested; what roma does not have (symmetry-aware errors, Markley averaging with sign
invariance and weights) is written here.
"""

from __future__ import annotations

import math

import roma
import torch
from torch import Tensor

_EPS = 1e-8


def rot6d_to_matrix(x: Tensor) -> Tensor:
    """Rotation matrices from the 6D representation (first two columns, Gram–Schmidt).

    Args:
        x: ``(..., 6)``, the first column of R followed by the second.

    Returns:
        ``(..., 3, 3)`` rotation matrices whose first column is ``x[..., :3]`` normalised.
    """
    cols = torch.stack([x[..., 0:3], x[..., 3:6]], dim=-1)
    return roma.special_gramschmidt(cols, epsilon=_EPS)


def matrix_to_rot6d(rot: Tensor) -> Tensor:
    """The 6D representation ``[r1, r2]`` (first two columns) of rotation matrices ``(..., 3, 3)``."""
    return torch.cat([rot[..., :, 0], rot[..., :, 1]], dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices from quaternions ``(..., 4)`` in xyzw order (normalised first)."""
    return roma.unitquat_to_rotmat(q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS))


def matrix_to_quat(rot: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` in xyzw order from rotation matrices ``(..., 3, 3)``."""
    return roma.rotmat_to_unitquat(rot)


def quat_wxyz_to_xyzw(q: Tensor) -> Tensor:
    """Reorder quaternions from wxyz to xyzw."""
    return roma.quat_wxyz_to_xyzw(q)


def axis_angle_to_matrix(rotvec: Tensor) -> Tensor:
    """Rotation matrices from rotation vectors ``(..., 3)`` (axis × angle in radians)."""
    return roma.rotvec_to_rotmat(rotvec)


def matrix_to_axis_angle(rot: Tensor) -> Tensor:
    """Rotation vectors ``(..., 3)`` from rotation matrices."""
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
    scale = torch.linalg.det(srot).abs().clamp_min(_EPS) ** (1.0 / 3.0)
    return srot / scale[..., None, None], scale


def project_to_so3(mat: Tensor) -> Tensor:
    """The nearest rotation (in Frobenius norm) to each ``(..., 3, 3)`` matrix."""
    return roma.special_procrustes(mat)


def _safe_acos(cos: Tensor) -> Tensor:
    # Clip before arccos, or rounding past ±1 turns into NaN.
    return torch.acos(cos.clamp(-1.0, 1.0))


def geodesic_angle(rot_a: Tensor, rot_b: Tensor) -> Tensor:
    """Angle in radians of the relative rotation ``rot_a · rot_bᵀ``, in ``[0, π]``.

    Uses ``arccos((tr − 1)/2)`` clipped to ``[−1, 1]``, as the NOCS evaluation code does. Its
    gradient is unbounded at 0 and π; use :func:`geodesic_angle_stable` to train on it.
    """
    trace = torch.einsum("...ij,...ij->...", rot_a, rot_b)
    return _safe_acos((trace - 1.0) / 2.0)


def geodesic_angle_stable(rot_a: Tensor, rot_b: Tensor) -> Tensor:
    """Same angle as :func:`geodesic_angle`, computed with atan2 (accurate near 0 and π)."""
    return roma.rotmat_geodesic_distance(rot_a, rot_b)


def y_axis_angle(rot_a: Tensor, rot_b: Tensor) -> Tensor:
    """Angle in radians between the object y axes of two rotations, in ``[0, π]``.

    This is the NOCS rotation error of y-symmetric objects (bottle, bowl, can, mug with hidden
    handle): it ignores any rotation about the object's own y axis.
    """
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
        quats: ``(..., K, 4)`` quaternions (normalised here).
        weights: Optional non-negative ``(..., K)`` weights; zero weights drop candidates.

    Returns:
        ``(..., 4)`` unit quaternions.
    """
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    if weights is None:
        weights = torch.ones(q.shape[:-1], dtype=q.dtype, device=q.device)
    m = torch.einsum("...k,...ki,...kj->...ij", weights.to(q.dtype), q, q)
    # eigh on a 4x4 symmetric matrix; float64 keeps near-degenerate cases accurate.
    _, vecs = torch.linalg.eigh(m.double())
    avg = vecs[..., :, -1].to(q.dtype)
    pivot = avg.abs().argmax(dim=-1, keepdim=True)
    sign = torch.sign(torch.gather(avg, -1, pivot))
    return avg * torch.where(sign == 0, torch.ones_like(sign), sign)


def average_rotations(rots: Tensor, weights: Tensor | None = None) -> Tensor:
    """Markley average of rotation matrices ``(..., K, 3, 3)`` → ``(..., 3, 3)``."""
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
