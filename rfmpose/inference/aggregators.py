"""Aggregators: one pose from K weighted candidates.

Interface::

    rotation, translation = aggregator(rotations, translations, rot_weights, trans_weights)

with ``rotations`` ``(B, K, 3, 3)``, ``translations`` ``(B, K, 3)`` and optional non-negative
weights ``(B, K)`` (the rankers' keep-masks; None means all ones). Returns ``(B, 3, 3)`` and
``(B, 3)``. Rotation and translation are aggregated independently.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rfmpose.geometry import rotations as rot
from rfmpose.registry import register


def _weights(weights: Tensor | None, ref: Tensor) -> Tensor:
    if weights is None:
        return torch.ones(ref.shape[:2], dtype=ref.dtype, device=ref.device)
    return weights.to(ref.dtype)


def weighted_mean_translation(translations: Tensor, weights: Tensor | None) -> Tensor:
    """Weighted mean of ``(B, K, 3)`` translations."""
    w = _weights(weights, translations)
    return (w[..., None] * translations).sum(1) / w.sum(1, keepdim=True).clamp_min(1e-12)


class Aggregator:
    """Base class of aggregators."""

    def __call__(
        self,
        rotations: Tensor,
        translations: Tensor,
        rot_weights: Tensor | None = None,
        trans_weights: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """One rotation and one translation per object."""
        raise NotImplementedError


@register("aggregator", "markley", aliases=("quaternion_mean",))
class MarkleyAggregator(Aggregator):
    """Markley quaternion average of the rotations, weighted mean of the translations (default)."""

    def __call__(self, rotations, translations, rot_weights=None, trans_weights=None):
        """Markley average and weighted mean."""
        return (
            rot.average_rotations(rotations, _weights(rot_weights, translations)),
            weighted_mean_translation(translations, trans_weights),
        )


@register("aggregator", "mean", aliases=("chordal_mean",))
class MeanAggregator(Aggregator):
    """Plain (chordal) mean of the rotation matrices, projected back onto SO(3)."""

    def __call__(self, rotations, translations, rot_weights=None, trans_weights=None):
        """Projected weighted matrix mean and weighted mean translation."""
        w = _weights(rot_weights, translations)
        mean = (w[..., None, None] * rotations).sum(1) / w.sum(1)[..., None, None].clamp_min(1e-12)
        return rot.project_to_so3(mean), weighted_mean_translation(translations, trans_weights)


@register("aggregator", "best", aliases=("single",))
class BestCandidateAggregator(Aggregator):
    """The single candidate of highest weight (ties: the first); with a value ranker's mask
    and keep_ratio → 1/K this is the best-scored sample."""

    def __call__(self, rotations, translations, rot_weights=None, trans_weights=None):
        """Candidate of largest weight, rotation and translation picked independently."""
        batch = torch.arange(rotations.shape[0], device=rotations.device)
        ri = _weights(rot_weights, translations).argmax(1)
        ti = _weights(trans_weights, translations).argmax(1)
        return rotations[batch, ri], translations[batch, ti]
