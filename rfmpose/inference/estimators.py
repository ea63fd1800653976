"""Registered estimators (kind ``estimator``): baselines that turn a batch into poses.

Interface: ``estimate_samples(batch) -> {"R": (B,3,3), "t": (B,3)}`` (plus ``"size": (B,3)``
when predicted), ``batch`` being a collated batch of object samples
(``docs/developer/contracts.md``), the interface :class:`rfmpose.PoseEstimator` also has for
trained models. ``name`` is the row label of reports.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from rfmpose.registry import register


@register("estimator", "centroid")
class CentroidEstimator:
    """Trivial baseline: identity rotation, the observed points' centroid as translation.

    It is the "baseline: centroid" row of every report: any trained model must beat it.
    """

    name = "baseline: centroid"

    def estimate_samples(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        """Identity rotations and the centroids of ``batch["points"]`` ``(B, N, 3)``."""
        points = torch.as_tensor(batch["points"])
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
        b = points.shape[0]
        rot = torch.eye(3, dtype=points.dtype, device=points.device).expand(b, 3, 3).clone()
        return {"R": rot, "t": points.mean(dim=1)}
