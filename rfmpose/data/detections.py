"""Mask R-CNN detections in SPD's ``results_*.pkl`` layout, and their match to the labelled
instances of a frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rfmpose.categories import CATEGORIES
from rfmpose.data.readers import one_line, read_data_pickle
from rfmpose.errors import UserError

#: A detection takes the pose of a same-class labelled instance only above this mask IoU.
MIN_IOU = 0.1


def read_detections(path: Path, image_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Mask R-CNN ``results_*.pkl`` (SPD's layout): masks ``(H, W, N)`` bool, class ids
    ``(N,)`` int64 in 1..6, scores ``(N,)`` float64.

    Read as plain data only (:func:`~rfmpose.data.readers.read_data_pickle`).

    Raises:
        UserError: Unreadable, missing keys, masks not the size of the frame, counts that
            disagree, class ids outside 1..6, or NaN scores.
    """
    expected = "expected a dict with pred_masks (H, W, N), pred_class_ids (N,), pred_scores (N,)"
    det = read_data_pickle(path, "detection file")
    try:
        masks = np.asarray(det["pred_masks"])
        classes, scores = np.asarray(det["pred_class_ids"]), np.asarray(det["pred_scores"])
    except Exception as exc:
        raise UserError(f"cannot read detection file {path} ({expected}): {one_line(exc)}") from None
    if masks.ndim == 2:
        masks = masks[..., None]
    if masks.ndim != 3 or masks.shape[:2] != tuple(image_shape):
        raise UserError(f"detection file {path}: pred_masks has shape {masks.shape}; expected "
                        f"({image_shape[0]}, {image_shape[1]}, N), the frame's size")
    n = masks.shape[-1]
    for name, arr in (("pred_class_ids", classes), ("pred_scores", scores)):
        if arr.shape != (n,) or arr.dtype.kind not in "biuf":
            raise UserError(f"detection file {path}: {name} has shape {arr.shape} and dtype {arr.dtype}; "
                            f"expected ({n},) numbers, one per mask")
    if not np.isfinite(scores).all():
        raise UserError(f"detection file {path}: pred_scores holds NaN or Inf")
    wrong = (classes < 1) | (classes > len(CATEGORIES)) | (classes != np.round(classes))
    if wrong.any():
        j = int(np.argmax(wrong))
        raise UserError(f"detection file {path}: pred_class_ids[{j}]={classes[j]} is not a NOCS class id 1..6")
    return masks.astype(bool), classes.astype(np.int64), scores.astype(np.float64)


def find_detection(det_dir: Path, prefix: Path) -> Path | None:
    """The ``results_*SCENE_NNNN.pkl`` of frame ``prefix`` in ``det_dir``, or None."""
    hits = sorted(det_dir.glob(f"results_*{prefix.parent.name}_{prefix.name}.pkl"))
    return hits[0] if hits else None


def match_instance(label: dict, mask: np.ndarray, det_mask: np.ndarray, det_class: int) -> int | None:
    """Index in ``label`` of the same-class instance whose mask (in the instance mask ``mask``)
    overlaps ``det_mask`` most, if its IoU exceeds :data:`MIN_IOU`; else None."""
    best, best_iou = None, MIN_IOU
    for j, inst in enumerate(label["instance_ids"]):
        if int(label["class_ids"][j]) != det_class:
            continue
        g = mask == int(inst)
        iou = (g & det_mask).sum() / max((g | det_mask).sum(), 1)
        if iou > best_iou:
            best, best_iou = j, iou
    return best
