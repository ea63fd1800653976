"""A robust aggregator: Markley average, drop the candidates farthest from it, average again."""

from __future__ import annotations

import torch

from rfmpose.geometry import rotations as rot
from rfmpose.inference.aggregators import Aggregator, weighted_mean_translation


class TrimmedMarkley(Aggregator):
    """Two-pass Markley average that ignores the ``trim`` fraction of outlying rotations.

    Args:
        trim: Fraction of the kept candidates dropped in the second pass (0 ≤ trim < 1).
    """

    def __init__(self, trim: float = 0.2) -> None:
        if not 0.0 <= trim < 1.0:
            raise ValueError(f"trim must be in [0, 1), got {trim}")
        self.trim = trim

    def __call__(self, rotations, translations, rot_weights=None, trans_weights=None):
        """Trimmed Markley average of rotations, weighted mean of translations."""
        w = torch.ones(rotations.shape[:2], dtype=rotations.dtype) if rot_weights is None else rot_weights.to(rotations.dtype)
        first = rot.average_rotations(rotations, w)
        err = rot.geodesic_angle(rotations, first[:, None])
        err = torch.where(w > 0, err, torch.full_like(err, float("inf")))
        kept = (w > 0).sum(1)
        drop = (kept.to(rotations.dtype) * self.trim).floor().long()
        order = err.argsort(dim=1, descending=True)
        rank = torch.empty_like(order).scatter_(1, order, torch.arange(order.shape[1]).expand_as(order))
        w2 = torch.where(rank < drop[:, None], torch.zeros_like(w), w)
        return rot.average_rotations(rotations, w2), weighted_mean_translation(translations, trans_weights)
