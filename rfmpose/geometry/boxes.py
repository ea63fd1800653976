"""3D bounding boxes and the 3D IoU of the NOCS evaluation, in CATRE's corrected form.

A box is given by a pose ``(R, t)`` (object → camera, scale removed) and its metric side
lengths ``size`` in the object frame (NOCS size × scale), so that its corners are
``R · (±size/2) + t``. That is the same box as NOCS's ``sRT`` applied to ``±nocs_size/2``.

The IoU is that of the two *axis-aligned boxes in the camera frame* around the transformed
corners. The NOCS/SPD code takes the min/max of the corners over the wrong axis; CATRE's fix,
reproduced here, takes it per camera axis over the 8 corners. For y-symmetric objects the
prediction is rotated about its own y axis in ``symmetry_steps`` steps of ``360°/symmetry_steps`` (NOCS: 20 × 18°)
and the best IoU is kept.
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor

from rfmpose.geometry.rotations import _check_broadcast, check_tensor, rotation_about_y

#: Signs of the 8 corners of a box centred at the origin, ``(8, 3)``.
_CORNER_SIGNS = (
    (1, 1, 1),
    (1, 1, -1),
    (-1, 1, 1),
    (-1, 1, -1),
    (1, -1, 1),
    (1, -1, -1),
    (-1, -1, 1),
    (-1, -1, -1),
)


def box_corners(size: Tensor) -> Tensor:
    """The 8 corners ``±size/2`` of boxes centred at the origin, ``(..., 8, 3)``."""
    signs = torch.tensor(_CORNER_SIGNS, dtype=size.dtype, device=size.device)
    return signs * (size[..., None, :] / 2.0)


def transformed_corners(rot: Tensor, trans: Tensor, size: Tensor) -> Tensor:
    """Corners ``R · (±size/2) + t`` in the camera frame, ``(..., 8, 3)``."""
    corners = box_corners(size)
    return torch.einsum("...ij,...kj->...ki", rot, corners) + trans[..., None, :]


def camera_aabb(rot: Tensor, trans: Tensor, size: Tensor) -> tuple[Tensor, Tensor]:
    """Min and max corners ``(..., 3)`` of the camera-frame axis-aligned box around a posed box."""
    corners = transformed_corners(rot, trans, size)
    return corners.amin(dim=-2), corners.amax(dim=-2)


def aabb_iou(min_a: Tensor, max_a: Tensor, min_b: Tensor, max_b: Tensor) -> Tensor:
    """IoU of axis-aligned boxes given by their min and max corners ``(..., 3)``."""
    lo = torch.maximum(min_a, min_b)
    hi = torch.minimum(max_a, max_b)
    inter = (hi - lo).clamp_min(0.0).prod(dim=-1)
    vol_a = (max_a - min_a).prod(dim=-1)
    vol_b = (max_b - min_b).prod(dim=-1)
    union = vol_a + vol_b - inter
    return torch.where(union > 0, inter / union.clamp_min(1e-30), torch.zeros_like(inter))


#: The forms of :func:`iou_3d`: ``catre`` (the boxes' camera-frame axis-aligned hulls, the
#: corrected computation) and ``nocs`` (the NOCS/SPD/GenPose code's, min/max over each corner's
#: coordinates instead of over the corners).
IOU_FORMS = ("catre", "nocs")


def nocs_form_iou(corners_a: Tensor, corners_b: Tensor) -> Tensor:
    """The 3D IoU as the NOCS evaluation code computes it, of corners ``(..., 8, 3)`` in NOCS's order.

    That code holds a box's corners as a ``3 × 8`` array and takes ``amax(axis=0)``: the max
    over each corner's three coordinates, an 8-vector, not the box's extent per axis. It then
    multiplies eight "overlaps" of corner-wise ranges; the number is what SPD, DualPoseNet and
    GenPose report as IoU and is not a volume ratio of the boxes.
    """
    max_a, min_a = corners_a.amax(dim=-1), corners_a.amin(dim=-1)
    max_b, min_b = corners_b.amax(dim=-1), corners_b.amin(dim=-1)
    overlap = torch.minimum(max_a, max_b) - torch.maximum(min_a, min_b)
    inter = torch.where((overlap < 0).any(dim=-1), torch.zeros_like(overlap[..., 0]), overlap.prod(dim=-1))
    union = (max_a - min_a).prod(dim=-1) + (max_b - min_b).prod(dim=-1) - inter
    iou = torch.where(union > 0, inter / union.clamp_min(1e-30), torch.zeros_like(inter))
    return torch.nan_to_num(iou, nan=0.0, posinf=0.0, neginf=0.0)


def _posed_iou(rot: Tensor, trans: Tensor, size: Tensor, gt_corners: Tensor, form: str) -> Tensor:
    """The IoU of boxes at poses ``(rot, trans)`` with boxes of corners ``gt_corners (..., 8, 3)``."""
    corners = transformed_corners(rot, trans, size)
    if form == "nocs":
        return nocs_form_iou(corners, gt_corners)
    return aabb_iou(corners.amin(dim=-2), corners.amax(dim=-2), gt_corners.amin(dim=-2), gt_corners.amax(dim=-2))


def iou_3d(rot_pred: Tensor, trans_pred: Tensor, size_pred: Tensor, rot_gt: Tensor, trans_gt: Tensor,
           size_gt: Tensor, symmetric: Tensor | bool = False, symmetry_steps: int = 20,
           form: str = "catre") -> Tensor:
    """3D IoU of predicted and ground-truth boxes (by default CATRE's corrected NOCS IoU).

    Args:
        rot_pred: ``(..., 3, 3)`` predicted rotations (scale removed).
        trans_pred: ``(..., 3)`` predicted translations, metres.
        size_pred: ``(..., 3)`` predicted metric box sizes.
        rot_gt: ``(..., 3, 3)`` ground-truth rotations.
        trans_gt: ``(..., 3)`` ground-truth translations.
        size_gt: ``(..., 3)`` ground-truth metric box sizes.
        symmetric: bool or bool tensor broadcastable to the batch shape; where True the
            prediction is also rotated about its y axis by ``k · 360°/symmetry_steps``, ``k < symmetry_steps``,
            and the best IoU is kept (the ground-truth class and handle flag decide it).
        symmetry_steps: Number of rotations tried for symmetric objects (NOCS: 20).
        form: ``catre`` (the overlap of the boxes' camera-frame axis-aligned hulls) or ``nocs``
            (:func:`nocs_form_iou`, the number the NOCS code and the papers using it report).

    Returns:
        ``(...)`` IoU in ``[0, 1]``; a box with NaN or Inf in its pose or size overlaps nothing
        (IoU 0).

    Raises:
        ValueError: Wrong shapes or dtypes, batch shapes that do not broadcast, or ``symmetry_steps < 1``.
    """
    args = {"rot_pred": (rot_pred, (3, 3)), "trans_pred": (trans_pred, (3,)), "size_pred": (size_pred, (3,)),
            "rot_gt": (rot_gt, (3, 3)), "trans_gt": (trans_gt, (3,)), "size_gt": (size_gt, (3,))}
    for name, (x, tail) in args.items():
        check_tensor("iou_3d", name, x, tail)
    batch = {name: x.shape[: x.ndim - len(tail)] for name, (x, tail) in args.items()}
    if not isinstance(symmetric, bool):
        batch["symmetric"] = torch.as_tensor(symmetric).shape
    _check_broadcast("iou_3d", **batch)
    if isinstance(symmetry_steps, bool) or not isinstance(symmetry_steps, numbers.Integral) or symmetry_steps < 1:
        raise ValueError(f"iou_3d: symmetry_steps={symmetry_steps!r}; expected an integer >= 1 (NOCS: 20)")
    if form not in IOU_FORMS:
        raise ValueError(f"iou_3d: form={form!r}; expected one of {', '.join(IOU_FORMS)}")
    gt_corners = transformed_corners(rot_gt, trans_gt, size_gt)
    plain = _posed_iou(rot_pred, trans_pred, size_pred, gt_corners, form)
    if isinstance(symmetric, bool) and not symmetric:
        return plain
    angles = torch.arange(symmetry_steps, dtype=rot_pred.dtype, device=rot_pred.device) * (
        2.0 * math.pi / symmetry_steps
    )
    ry = rotation_about_y(angles)  # (symmetry_steps, 3, 3)
    # Rotate about the object's own y axis: R · Ry(k·Δ), as NOCS does with RT_1 @ Ry.
    rots = rot_pred[..., None, :, :] @ ry
    best = _posed_iou(rots, trans_pred[..., None, :], size_pred[..., None, :], gt_corners[..., None, :, :],
                      form).amax(dim=-1)
    if isinstance(symmetric, bool):
        return best
    sym = torch.as_tensor(symmetric, device=plain.device).bool()
    return torch.where(sym, best, plain)
