"""Rankers: choose which of K candidate poses go into the average.

A ranker maps per-candidate scores to 0/1 keep-weights, for rotation and translation
independently (the paper ranks rotations by V_rot and translations by V_trans). Interface::

    rot_keep, trans_keep = ranker(rot_scores, trans_scores, keep_ratio=0.6)

``rot_scores`` and ``trans_scores`` are ``(B, K)``; higher is better. A ranker that needs no
scores ignores them (they may be None; ``num_candidates`` and ``batch_size`` then give the
shape). The returned weights are ``(B, K)`` floats in {0, 1} with exactly
``keep_count(K, keep_ratio)`` ones per row (all K for ``none``).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from rfmpose.registry import register


def keep_count(num_candidates: int, keep_ratio: float) -> int:
    """How many of ``num_candidates`` a keep-ratio keeps: ``ceil(ρ·K)``, at least 1.

    Raises:
        ValueError: If ``keep_ratio`` is not in (0, 1].
    """
    if not 0.0 < keep_ratio <= 1.0:
        raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
    return max(1, min(num_candidates, math.ceil(keep_ratio * num_candidates - 1e-9)))


def top_k_mask(scores: Tensor, keep: int) -> Tensor:
    """0/1 float mask ``(B, K)`` of the ``keep`` highest scores in each row."""
    idx = scores.topk(keep, dim=-1).indices
    return torch.zeros_like(scores, dtype=torch.float32).scatter_(-1, idx, 1.0)


def _top_ratio_masks(rot_scores: Tensor, trans_scores: Tensor, keep_ratio: float) -> tuple[Tensor, Tensor]:
    """Masks of the top ρ of each score table, independently."""
    keep = keep_count(rot_scores.shape[-1], keep_ratio)
    return top_k_mask(rot_scores, keep), top_k_mask(trans_scores, keep)


def _shape(rot_scores, trans_scores, num_candidates, batch_size) -> tuple[tuple[int, int], torch.device]:
    ref = rot_scores if rot_scores is not None else trans_scores
    if ref is not None:
        return tuple(ref.shape), ref.device
    if num_candidates is None:
        raise ValueError("a ranker given no scores needs num_candidates")
    return (int(batch_size or 1), int(num_candidates)), torch.device("cpu")


#: What ``ranker=auto`` ranks by, in order of preference: the first score the model has.
BEST_ORDER = ("scorer", "value", "box_fit")

#: What a ranker may rank by (:attr:`Ranker.ranks_by`).
SOURCES = ("nothing", "value", "scorer", "box_fit", "ground_truth", "best")


def resolve_source(ranks_by: str, available: Any) -> str | None:
    """The scores a ranker reads, given what is ``available`` (a collection of ``scorer``,
    ``value``, ``box_fit``): ``best`` (``auto``) takes the first of :data:`BEST_ORDER` there
    is; ``nothing`` reads none (None); any other source is read as it is (and is an error later
    when it is missing). The one place where the ``auto`` rule is written."""
    if ranks_by == "best":
        return next((source for source in BEST_ORDER if source in available), None)
    return None if ranks_by == "nothing" else ranks_by


def model_scores(model: Any) -> set[str]:
    """The scores a :class:`~rfmpose.models.pose_model.PoseModel` can give its candidates:
    ``scorer`` (a scorer), ``value`` (a critic), ``box_fit`` (a size head)."""
    have = {"scorer": getattr(model, "scorer", None), "value": getattr(model, "critic", None),
            "box_fit": getattr(model, "size", None)}
    return {name for name, part in have.items() if part is not None}


class Ranker:
    """Base class of rankers.

    Attributes:
        ranks_by: What the ranker reads, the one statement of its needs: ``nothing`` (``none``,
            ``random``), ``value`` (the critic's values V_rot, V_trans: a stage-2 model),
            ``scorer`` (the scorer's s_rot, s_trans: a ``stage=scorer`` model), ``box_fit`` (the
            cloud and the predicted size, through :meth:`BoxFitRanker.geometric_scores`),
            ``ground_truth`` (minus the true errors: evaluation-only oracles) or ``best``
            (``auto``: the first of :data:`BEST_ORDER` the model has, :func:`resolve_source`).
    """

    ranks_by = "nothing"

    def __call__(
        self,
        rot_scores: Tensor | None,
        trans_scores: Tensor | None,
        keep_ratio: float,
        num_candidates: int | None = None,
        batch_size: int | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Keep-weights for rotations and translations, each ``(B, K)``."""
        raise NotImplementedError


@register("ranker", "value", aliases=("critic",))
class ValueRanker(Ranker):
    """Keep the top ρ by the critic: rotations by V_rot, translations by V_trans."""

    ranks_by = "value"
    #: The error when the model has no such scores.
    missing = "the value ranker needs critic scores; this model has no critic"

    def __call__(self, rot_scores, trans_scores, keep_ratio, num_candidates=None, batch_size=None):
        """Top-ρ masks of the two score tables."""
        if rot_scores is None or trans_scores is None:
            raise ValueError(self.missing)
        return _top_ratio_masks(rot_scores, trans_scores, keep_ratio)


@register("ranker", "scorer", aliases=("learned",))
class ScorerRanker(ValueRanker):
    """Keep the top ρ by the model's scorer (:mod:`rfmpose.models.scorer`): rotations by
    ``s_rot``, translations by ``s_trans``. Needs a model fitted with ``stage=scorer``."""

    ranks_by = "scorer"
    missing = "the scorer ranker needs scorer scores; this model has no scorer"


def box_outside_distances(rotations: Tensor, translations: Tensor, points: Tensor, size: Tensor,
                          margin: float) -> Tensor:
    """Distances ``(B, K, N)`` (metres) of clouds ``points (B, N, 3)`` outside the boxes of sides
    ``size (B, 3)`` widened by ``margin`` at poses ``(B, K, 3, 3)``, ``(B, K, 3)`` (0 inside)."""
    local = torch.einsum("bkji,bknj->bkni", rotations, points[:, None] - translations[:, :, None])
    half = size[:, None, None] * (0.5 * (1.0 + margin))
    return (local.abs() - half).clamp(min=0).norm(dim=-1)


@register("ranker", "box_fit", aliases=("box",))
class BoxFitRanker(Ranker):
    """Keep the top ρ by how well the observed cloud fits each candidate's box.

    A candidate ``(R, t)`` maps the cloud into its object frame, ``p_c = Rᵀ(p − t)``; its score
    is minus the mean distance of those points outside the box of the predicted size, widened
    by ``margin`` (a partial, noisy cloud and an imperfect size never fit exactly). The same
    score ranks rotations and translations. Needs a model with a size head. Not in the paper:
    a fixed geometric check that needs no training.

    Args:
        margin: Relative widening of the box sides (0.2: 20 %).
    """

    ranks_by = "box_fit"

    def __init__(self, margin: float = 0.2) -> None:
        if not margin >= 0:
            raise ValueError(f"box_fit margin must be >= 0, got {margin}")
        self.margin = float(margin)

    def geometric_scores(self, rotations: Tensor, translations: Tensor, points: Tensor, size: Tensor) -> tuple[Tensor, Tensor]:
        """Scores ``(B, K)`` (higher is better) of candidates ``(B, K, 3, 3)``, ``(B, K, 3)`` for
        clouds ``points (B, N, 3)`` and box sides ``size (B, 3)``, all in metres; returned for
        rotation and translation alike."""
        score = -box_outside_distances(rotations, translations, points, size, self.margin).mean(-1)
        return score, score

    def __call__(self, rot_scores, trans_scores, keep_ratio, num_candidates=None, batch_size=None):
        """Top-ρ masks of the two score tables (from :meth:`geometric_scores`)."""
        if rot_scores is None or trans_scores is None:
            raise ValueError("the box_fit ranker needs scores from geometric_scores")
        return _top_ratio_masks(rot_scores, trans_scores, keep_ratio)


@register("ranker", "none", aliases=("all", "mean"))
class KeepAllRanker(Ranker):
    """Keep every candidate (plain averaging); ignores ``keep_ratio``."""

    def __call__(self, rot_scores, trans_scores, keep_ratio, num_candidates=None, batch_size=None):
        """All-ones masks."""
        shape, device = _shape(rot_scores, trans_scores, num_candidates, batch_size)
        ones = torch.ones(shape, dtype=torch.float32, device=device)
        return ones, ones.clone()


@register("ranker", "auto")
class AutoRanker(Ranker):
    """Rank by the best score the model has: its scorer's (stage=scorer), else its critic's
    values (stage=ppo), else the box fit of its size head (``box_fit``), else keep all candidates.

    The default of the configs, so that one command evaluates any model sensibly.

    Args:
        margin: The box fit's margin (:class:`BoxFitRanker`).
    """

    ranks_by = "best"

    def __init__(self, margin: float = 0.2) -> None:
        self.box_fit = BoxFitRanker(margin)

    def geometric_scores(self, rotations: Tensor, translations: Tensor, points: Tensor, size: Tensor) -> tuple[Tensor, Tensor]:
        """The box-fit scores (:meth:`BoxFitRanker.geometric_scores`), read only without learned scores."""
        return self.box_fit.geometric_scores(rotations, translations, points, size)

    def __call__(self, rot_scores, trans_scores, keep_ratio, num_candidates=None, batch_size=None):
        """Top-ρ masks of the scores it was given (scorer, critic or box fit), all-ones masks without."""
        if rot_scores is not None and trans_scores is not None:
            return _top_ratio_masks(rot_scores, trans_scores, keep_ratio)
        return KeepAllRanker()(None, None, keep_ratio, num_candidates, batch_size)


@register("ranker", "random")
class RandomRanker(Ranker):
    """Keep a uniformly random ρ-subset (the same subset for rotation and translation).

    Args:
        seed: Seed of the ranker's own generator, for reproducible ablations.
    """

    def __init__(self, seed: int = 0) -> None:
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, rot_scores, trans_scores, keep_ratio, num_candidates=None, batch_size=None):
        """Random top-ρ masks."""
        shape, device = _shape(rot_scores, trans_scores, num_candidates, batch_size)
        noise = torch.rand(shape, generator=self.generator)
        mask = top_k_mask(noise, keep_count(shape[-1], keep_ratio)).to(device)
        return mask, mask.clone()


@register("ranker", "oracle", aliases=("ground_truth",))
class OracleRanker(Ranker):
    """Keep the top ρ by true error (ablation only: it reads ground truth).

    The caller passes negative errors as scores: ``-rotation_error`` and ``-translation_error``.
    Training and prediction refuse this ranker; only evaluation may use it.
    """

    ranks_by = "ground_truth"

    def __call__(self, rot_scores, trans_scores, keep_ratio, num_candidates=None, batch_size=None):
        """Top-ρ masks of the negative errors."""
        keep = keep_count(rot_scores.shape[-1], keep_ratio)
        return top_k_mask(rot_scores, keep), top_k_mask(trans_scores, keep)
