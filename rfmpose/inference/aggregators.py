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


@register("aggregator", "mode", aliases=("mode_mean",))
class ModeAggregator(Aggregator):
    """The mean of the densest mode of the kept candidates (not in the paper nor GenPose).

    When the candidates split into modes (a camera seen front or back), any average of all of
    them is a pose in neither. This finds, among the candidates the ranker kept, the one with the
    most kept weight within ``bandwidth_deg`` of it (geodesic angle), takes the candidates within
    that angle of it as the mode, and returns the Markley average of their rotations and the
    mean of their translations (of those the translation ranker kept, where any are). With one
    mode it returns about what ``markley`` does. Candidates of a symmetric object spread about
    its axis; the mode is then a slice of that spread, whose average keeps the axis.

    Args:
        bandwidth_deg: Angle that makes a mode (degrees).
    """

    def __init__(self, bandwidth_deg: float = 45.0) -> None:
        if not 0.0 < bandwidth_deg <= 180.0:
            raise ValueError(f"mode bandwidth_deg must be in (0, 180], got {bandwidth_deg}")
        self.cos_bandwidth = float(torch.cos(torch.deg2rad(torch.tensor(float(bandwidth_deg)))))

    def mode_mask(self, rotations: Tensor, weights: Tensor) -> Tensor:
        """0/1 mask ``(B, K)`` of the densest mode among candidates of positive ``weights``."""
        trace = torch.einsum("bkij,blij->bkl", rotations, rotations)  # tr(R_kᵀ R_l)
        near = ((trace - 1.0) / 2.0 >= self.cos_bandwidth - 1e-6).to(weights.dtype)
        density = (near * weights[:, None, :]).sum(-1).masked_fill(weights <= 0, -1.0)
        centre = density.argmax(1)
        return near[torch.arange(len(centre), device=centre.device), centre] * (weights > 0).to(weights.dtype)

    def __call__(self, rotations, translations, rot_weights=None, trans_weights=None):
        """Markley average and mean translation of the densest mode."""
        w_rot = _weights(rot_weights, translations)
        mode = self.mode_mask(rotations, w_rot)
        w_trans = mode * _weights(trans_weights, translations)
        w_trans = torch.where(w_trans.sum(1, keepdim=True) > 0, w_trans, mode)
        return rot.average_rotations(rotations, mode * w_rot), weighted_mean_translation(translations, w_trans)
