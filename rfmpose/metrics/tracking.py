"""Tracking metrics of the CAPTRA protocol: per category, over every tracked frame, the mean
rotation error (°), the mean translation error (cm) and the 5°5cm accuracy; then their
unweighted means over the categories present.

The errors are those of :mod:`rfmpose.metrics.errors` (symmetry decided by the ground-truth
class and handle flag). Frame 0 of each trajectory is the perturbed ground truth; whether it is
scored is up to the caller (CAPTRA scores every frame it predicts).
"""

from __future__ import annotations

from typing import Any

from torch import Tensor

from rfmpose.categories import CATEGORIES
from rfmpose.metrics.pose_accuracy import PoseAccuracy


class TrackingMetrics(PoseAccuracy):
    """Mean rotation / translation error and 5°5cm accuracy per category, for tracking.

    ``update(preds, target)`` is that of :class:`PoseAccuracy` (one call per frame or per
    batch of frames; any order). ``compute()`` returns tensors:

    - ``rot_err`` ``(C,)`` mean rotation error in degrees (NaN for absent categories),
      ``trans_err`` ``(C,)`` in cm, ``acc_5deg5cm`` ``(C,)`` fraction, ``count`` ``(C,)``;
    - ``mean_rot_err``, ``mean_trans_err``, ``mean_acc_5deg5cm``: unweighted means over the
      categories present.

    Args:
        num_classes: Number of categories.
        strict: ``<`` instead of ``≤`` at 5° and 5 cm.
    """

    def __init__(self, num_classes: int = len(CATEGORIES), strict: bool = False, **kwargs: Any):
        super().__init__(thresholds=((5, 5),), num_classes=num_classes, strict=strict, **kwargs)

    def compute(self) -> dict[str, Tensor]:
        """Per-category and mean tracking metrics."""
        res = super().compute()
        return {
            "rot_err": res["rot_err"],
            "trans_err": res["trans_err"],
            "acc_5deg5cm": res["acc"][:, 0],
            "count": res["count"],
            "mean_rot_err": res["mean_rot_err"],
            "mean_trans_err": res["mean_trans_err"],
            "mean_acc_5deg5cm": res["mean_acc"][0],
        }

    def summary(self, categories=CATEGORIES) -> dict[str, Any]:
        """Plain floats: ``{"mean": {...}, "per_category": {name: {...}}}`` with keys
        ``rot_err``, ``trans_err``, ``5deg5cm`` (fraction) and, per category, ``count``."""
        res = self.compute()
        per = {}
        for c, name in enumerate(categories[: self.num_classes]):
            per[name] = {
                "rot_err": float(res["rot_err"][c]),
                "trans_err": float(res["trans_err"][c]),
                "5deg5cm": float(res["acc_5deg5cm"][c]),
                "count": int(res["count"][c]),
            }
        mean = {
            "rot_err": float(res["mean_rot_err"]),
            "trans_err": float(res["mean_trans_err"]),
            "5deg5cm": float(res["mean_acc_5deg5cm"]),
        }
        return {"mean": mean, "per_category": per}
