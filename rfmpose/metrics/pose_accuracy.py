"""Pose accuracy at (degree, cm) thresholds, per category and averaged over categories.

"Acc" at ``(d°, s cm)`` is the fraction of instances whose rotation error is ``≤ d`` and whose
translation error is ``≤ s`` (``<`` with ``strict=True``, as Omni6DPose does), computed per
category and then averaged without weights over the categories present. The metric also keeps
the mean rotation and translation errors per category.

Every state is a per-category sum (``dist_reduce_fx="sum"``), so the metric is exact under
DDP, ``merge_state`` and any split of the data into ``update`` calls.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from rfmpose.categories import CATEGORIES
from rfmpose.metrics.errors import DEFAULT_THRESHOLDS, pose_errors, thresholds_key


class PoseAccuracy(Metric):
    """Accuracy at ``(degree, cm)`` thresholds and mean errors, per category.

    ``update(preds, target)`` takes ``preds = {"R": (B,3,3), "t": (B,3)}`` and a batch of
    object samples ``target`` with ``R``, ``t``, ``category`` and ``handle_visible`` (see
    ``docs/developer/contracts.md``). Precomputed errors work too:
    ``preds = {"rot_err": (B,) degrees, "trans_err": (B,) cm}`` with ``target["category"]``.

    ``compute()`` returns a dict of tensors:

    - ``acc``: ``(C, T)`` accuracy per category and threshold (NaN for absent categories);
    - ``mean_acc``: ``(T,)`` unweighted mean over the categories present;
    - ``count``: ``(C,)`` instances per category;
    - ``rot_err`` / ``trans_err``: ``(C,)`` mean errors in degrees / cm (NaN when absent);
    - ``mean_rot_err`` / ``mean_trans_err``: their unweighted means over present categories.

    Args:
        thresholds: ``(degrees, cm)`` pairs; default 5°2cm, 5°5cm, 10°2cm, 10°5cm.
        num_classes: Number of categories (default: the 6 NOCS categories).
        strict: Use ``<`` instead of ``≤`` at the thresholds.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(
        self,
        thresholds: Sequence[Sequence[float]] = DEFAULT_THRESHOLDS,
        num_classes: int = len(CATEGORIES),
        strict: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.thresholds = tuple((float(d), float(s)) for d, s in thresholds)
        if not self.thresholds:
            raise ValueError("PoseAccuracy needs at least one (degree, cm) threshold")
        self.num_classes = int(num_classes)
        self.strict = bool(strict)
        c, t = self.num_classes, len(self.thresholds)
        self.add_state("correct", torch.zeros(c, t, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros(c, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("rot_err_sum", torch.zeros(c, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("trans_err_sum", torch.zeros(c, dtype=torch.float64), dist_reduce_fx="sum")

    @property
    def threshold_keys(self) -> list[str]:
        """Result keys of the thresholds, e.g. ``["5deg2cm", ...]``."""
        return [thresholds_key(d, s) for d, s in self.thresholds]

    def update(  # type: ignore[override]
        self, preds: Mapping[str, Any], target: Mapping[str, Any]
    ) -> None:
        """Add a batch: predicted ``R``, ``t`` (or errors) against the samples' ground truth."""
        if "rot_err" in preds and "trans_err" in preds:
            self._add(preds["rot_err"], preds["trans_err"], target["category"])
            return
        rot_err, trans_err = pose_errors(
            preds["R"],
            preds["t"],
            target["R"],
            target["t"],
            target["category"],
            target.get("handle_visible", True),
        )
        self._add(rot_err, trans_err, target["category"])

    def _add(self, rot_err: Tensor, trans_err: Tensor, category: Any) -> None:
        dev = self.count.device
        rot_err = torch.as_tensor(rot_err, dtype=torch.float64).reshape(-1).to(dev)
        trans_err = torch.as_tensor(trans_err, dtype=torch.float64).reshape(-1).to(dev)
        cat = torch.as_tensor(category).long().reshape(-1).to(dev)
        if not (rot_err.numel() == trans_err.numel() == cat.numel()):
            raise ValueError(
                f"PoseAccuracy got {rot_err.numel()} rotation errors, {trans_err.numel()} "
                f"translation errors and {cat.numel()} categories; expected equal counts"
            )
        if cat.numel() and (cat.min() < 0 or cat.max() >= self.num_classes):
            raise ValueError(
                f"category index out of range [0, {self.num_classes}): {cat.tolist()}"
            )
        deg = torch.tensor([d for d, _ in self.thresholds], dtype=torch.float64, device=dev)
        cm = torch.tensor([s for _, s in self.thresholds], dtype=torch.float64, device=dev)
        if self.strict:
            hit = (rot_err[:, None] < deg) & (trans_err[:, None] < cm)
        else:
            hit = (rot_err[:, None] <= deg) & (trans_err[:, None] <= cm)
        self.correct.index_add_(0, cat, hit.long())
        self.count += torch.bincount(cat, minlength=self.num_classes)
        self.rot_err_sum.index_add_(0, cat, rot_err)
        self.trans_err_sum.index_add_(0, cat, trans_err)

    def compute(self) -> dict[str, Tensor]:
        """Accuracy and mean errors per category and over the categories present."""
        count = self.count.to(torch.float64)
        present = self.count > 0
        denom = torch.where(present, count, torch.full_like(count, float("nan")))
        acc = self.correct.to(torch.float64) / denom[:, None]
        rot = self.rot_err_sum / denom
        trans = self.trans_err_sum / denom

        def mean(x: Tensor) -> Tensor:
            if not present.any():
                return torch.full(x.shape[1:], float("nan"), dtype=x.dtype, device=x.device)
            return x[present].mean(dim=0)

        return {
            "acc": acc,
            "mean_acc": mean(acc),
            "count": self.count.clone(),
            "rot_err": rot,
            "trans_err": trans,
            "mean_rot_err": mean(rot),
            "mean_trans_err": mean(trans),
        }


    def summary(self, categories: Sequence[str] = CATEGORIES) -> dict[str, Any]:
        """Plain floats: ``{"mean": {...}, "per_category": {name: {...}}}``.

        Keys: one per threshold (``5deg2cm`` ..., fractions), ``rot_err`` (°), ``trans_err``
        (cm) and, per category, ``count``. NaN marks categories without instances.
        """
        res = self.compute()
        keys = self.threshold_keys
        mean: dict[str, float] = {k: float(res["mean_acc"][i]) for i, k in enumerate(keys)}
        mean["rot_err"] = float(res["mean_rot_err"])
        mean["trans_err"] = float(res["mean_trans_err"])
        per: dict[str, dict[str, float]] = {}
        for c, name in enumerate(categories[: self.num_classes]):
            row = {k: float(res["acc"][c, i]) for i, k in enumerate(keys)}
            row["rot_err"] = float(res["rot_err"][c])
            row["trans_err"] = float(res["trans_err"][c])
            row["count"] = int(res["count"][c])
            per[name] = row
        return {"mean": mean, "per_category": per}
