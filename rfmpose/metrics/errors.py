"""Per-instance pose errors of the NOCS protocol: rotation in degrees, translation in cm.

The rotation error is the geodesic angle for camera, laptop and mugs with a visible handle,
and the angle between the object y axes for bottle, bowl, can and mugs with a hidden handle.
The *ground-truth* class and handle flag decide which form applies. Scale is removed from the
rotation blocks first (``R = sR / cbrt(det(sR))``). Both functions take torch tensors or
numpy arrays and answer in the same kind; they compute in float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rfmpose.categories import CATEGORIES, HANDLE_CATEGORY, SYMMETRIC_CATEGORIES
from rfmpose.geometry.rotations import remove_scale, rotation_error

#: Category indices (into :data:`CATEGORIES`) that are always y-symmetric.
SYMMETRIC_INDICES: tuple[int, ...] = tuple(
    i for i, name in enumerate(CATEGORIES) if name in SYMMETRIC_CATEGORIES
)
#: Category index of the mug, symmetric only while its handle is hidden.
HANDLE_INDEX: int = CATEGORIES.index(HANDLE_CATEGORY)


def _to_tensor(x: Any) -> Tensor:
    if isinstance(x, Tensor):
        return x.detach().to(torch.float64)
    return torch.as_tensor(np.array(x, dtype=np.float64))


def _category_tensor(category: Any) -> Tensor:
    """Category indices as int64; names (str) are accepted too."""
    if isinstance(category, Tensor):
        return category.detach().long()
    arr = np.asarray(category)
    if arr.dtype.kind in "US":
        arr = np.vectorize(CATEGORIES.index, otypes=[np.int64])(arr)
    return torch.as_tensor(arr.astype(np.int64))


def symmetric_mask(category: Any, handle_visible: Any = True) -> Tensor:
    """Where the y-axis form of the rotation error applies (bool tensor, batch shape).

    Args:
        category: Category indices (or names), any shape.
        handle_visible: Mug handle flags, broadcastable to ``category`` (ignored for other
            classes).
    """
    cat = _category_tensor(category)
    if isinstance(handle_visible, Tensor):
        handle = handle_visible.detach().bool().to(cat.device)
    else:
        handle = torch.as_tensor(np.array(handle_visible, dtype=bool), device=cat.device)
    sym = torch.zeros_like(cat, dtype=torch.bool)
    for idx in SYMMETRIC_INDICES:
        sym |= cat == idx
    return sym | ((cat == HANDLE_INDEX) & ~handle)


def rotation_error_deg(rot_pred: Any, rot_gt: Any, category: Any, handle_visible: Any = True):
    """Symmetry-aware rotation error in degrees, ``[0, 180]``.

    Args:
        rot_pred: ``(..., 3, 3)`` predicted rotations (a scaled ``sR`` block is fine).
        rot_gt: ``(..., 3, 3)`` ground-truth rotations.
        category: Ground-truth category indices (or names), shape ``(...)``.
        handle_visible: Ground-truth mug handle flags, shape ``(...)``.

    Returns:
        (Tensor | numpy.ndarray): A float64 tensor, or a numpy array when ``rot_pred`` is one.
    """
    numpy_out = not isinstance(rot_pred, Tensor)
    rp, _ = remove_scale(_to_tensor(rot_pred))
    rg, _ = remove_scale(_to_tensor(rot_gt).to(rp.device))
    sym = symmetric_mask(category, handle_visible).to(rp.device)
    deg = torch.rad2deg(rotation_error(rp, rg, sym))
    return deg.cpu().numpy() if numpy_out else deg


def translation_error_cm(t_pred: Any, t_gt: Any):
    """Translation error ``‖t_pred − t_gt‖ × 100`` in cm (translations in metres).

    Returns:
        (Tensor | numpy.ndarray): A float64 tensor, or a numpy array when ``t_pred`` is one.
    """
    numpy_out = not isinstance(t_pred, Tensor)
    tp = _to_tensor(t_pred)
    err = (tp - _to_tensor(t_gt).to(tp.device)).norm(dim=-1) * 100.0
    return err.cpu().numpy() if numpy_out else err


def pose_errors(
    rot_pred: Any, t_pred: Any, rot_gt: Any, t_gt: Any, category: Any, handle_visible: Any = True
):
    """``(rotation error in degrees, translation error in cm)``; see the two functions above."""
    return (
        rotation_error_deg(rot_pred, rot_gt, category, handle_visible),
        translation_error_cm(t_pred, t_gt),
    )


def relative_size_error(size_pred: Tensor, size_gt: Tensor) -> Tensor:
    """Per-instance relative size error ``mean over the 3 sides of |ŝ / s − 1|``, ``(...)``."""
    return (size_pred / size_gt.to(size_pred).clamp_min(1e-9) - 1).abs().mean(-1)


def thresholds_key(deg: float, cm: float) -> str:
    """The key of an accuracy threshold in results: ``5deg2cm``, ``10deg5cm``, ``5deg0.5cm``."""

    def num(x: float) -> str:
        return str(int(x)) if float(x).is_integer() else f"{x:g}"

    return f"{num(deg)}deg{num(cm)}cm"


def thresholds_label(deg: float, cm: float) -> str:
    """The column label of an accuracy threshold in tables: ``5°2cm``."""
    return thresholds_key(deg, cm).replace("deg", "°")


#: The four accuracy thresholds of the paper's tables, ``(degrees, cm)``.
DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = ((5, 2), (5, 5), (10, 2), (10, 5))

__all__: Sequence[str] = (
    "DEFAULT_THRESHOLDS",
    "HANDLE_INDEX",
    "SYMMETRIC_INDICES",
    "pose_errors",
    "rotation_error_deg",
    "symmetric_mask",
    "thresholds_key",
    "thresholds_label",
    "translation_error_cm",
)
