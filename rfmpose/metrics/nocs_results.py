"""NOCS-format result files: one ``results_<scene>_<frame>.pkl`` per image, as the NOCS, SPD and
GenPose evaluation scripts (``compute_degree_cm_mAP``) read them.

Each file is a pickled dict of numpy arrays (NOCS class ids are 1-based: bottle 1 … mug 6)::

    gt_class_ids (n,)  gt_bboxes (n, 4)  gt_RTs (n, 4, 4)  gt_scales (n, 3)  gt_handle_visibility (n,)
    pred_class_ids (m,)  pred_bboxes (m, 4)  pred_scores (m,)  pred_RTs (m, 4, 4)  pred_scales (m, 3)
    image_path (the frame id)

``RTs`` hold ``[[s·R, t], [0, 1]]`` in metres and ``scales`` the box extents divided by ``s``, the
NOCS convention (``s`` = the box diagonal, so ``s · scales`` is the metric size); boxes are
``(y1, x1, y2, x2)`` of the instance masks (zeros where the data has none; the 3D metrics never
read them). The ground truths of a frame are those of its evaluated crops, the same set that
``rfmpose eval``'s mAP scores (docs/evaluation.md, "NOCS result files").
"""

from __future__ import annotations

import pickle
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from rfmpose.categories import CATEGORIES
from rfmpose.errors import UserError

#: The folder of the files in an eval run folder.
NOCS_RESULTS_DIR = "nocs_results"


def _srt(R: Any, t: Any, size: Any) -> tuple[np.ndarray, np.ndarray]:
    """``[[s·R, t], [0, 1]]`` and ``size / s`` with ``s = |size|``."""
    size = np.asarray(size, np.float64)
    s = float(np.linalg.norm(size)) or 1.0
    rt = np.eye(4)
    rt[:3, :3] = s * np.asarray(R, np.float64)
    rt[:3, 3] = np.asarray(t, np.float64)
    return rt, size / s


def frame_result(records: list[Mapping[str, Any]]) -> dict[str, Any]:
    """The NOCS result dict of one frame's ``predictions.jsonl`` records (with sizes)."""
    class_ids = np.array([CATEGORIES.index(r["category"]) + 1 for r in records], np.int32)
    gt = [_srt(r["R_gt"], r["t_gt"], r["size_gt"]) for r in records]
    pred = [_srt(r["R_pred"], r["t_pred"], r["size_pred"]) for r in records]
    box = lambda key: np.array([r.get(key, [0, 0, 0, 0]) for r in records], np.int32).reshape(-1, 4)  # noqa: E731
    return {
        "image_path": str(records[0]["frame_id"]),
        "gt_class_ids": class_ids,
        "gt_bboxes": box("gt_bbox"),
        "gt_RTs": np.stack([g[0] for g in gt]),
        "gt_scales": np.stack([g[1] for g in gt]),
        "gt_handle_visibility": np.array([int(r["handle_visible"]) for r in records], np.int32),
        "pred_class_ids": class_ids.copy(),
        "pred_bboxes": box("bbox"),
        "pred_scores": np.array([r["score"] for r in records], np.float32),
        "pred_RTs": np.stack([p[0] for p in pred]),
        "pred_scales": np.stack([p[1] for p in pred]),
    }


def _file_names(frames: list[str]) -> dict[str, str]:
    """``results_<scene>_<frame>.pkl`` per frame id (the id's last two parts), or the whole id
    where two frames would share a name."""
    names = {f: "_".join(f.replace("\\", "/").split("/")[-2:]) for f in frames}
    if len(set(names.values())) < len(names):
        names = {f: f.replace("\\", "/").strip("/").replace("/", "_") for f in frames}
    return {f: f"results_{n}.pkl" for f, n in names.items()}


def nocs_result_files(records: Iterable[Mapping[str, Any]]) -> dict[str, bytes]:
    """The pickled result file of every frame of ``records``, by file name.

    Raises:
        UserError: Records without predicted or ground-truth sizes (the files need boxes).
    """
    by_frame: dict[str, list[Mapping[str, Any]]] = {}
    for r in records:
        if r.get("size_pred") is None or r.get("size_gt") is None:
            raise UserError("eval.nocs_results=true needs predicted and ground-truth sizes (a model with a size "
                            "head, data with sizes); this estimator or data has none")
        by_frame.setdefault(str(r["frame_id"]), []).append(r)
    names = _file_names(list(by_frame))
    return {names[f]: pickle.dumps(frame_result(recs), protocol=4) for f, recs in by_frame.items()}
