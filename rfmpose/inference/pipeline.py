"""Ranking and aggregation of K candidate poses: the last step of every estimate."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from rfmpose.errors import UserError


def rank_and_aggregate(
    rotations: Tensor,
    translations: Tensor,
    ranker: Any,
    aggregator: Any,
    keep_ratio: float,
    rot_scores: Tensor | None = None,
    trans_scores: Tensor | None = None,
    batch: Mapping[str, Any] | None = None,
    size: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """One pose per object from candidates ``(B, K, 3, 3)`` and ``(B, K, 3)``.

    Args:
        rotations: Candidate rotations.
        translations: Candidate translations.
        ranker: A ranker (``needs_scores`` rankers get ``rot_scores``/``trans_scores``;
            ``needs_ground_truth`` rankers get the negative true errors from ``batch``).
        aggregator: An aggregator.
        keep_ratio: ρ.
        rot_scores: Critic values ``V_rot`` ``(B, K)``, higher is better (None without a critic).
        trans_scores: Critic values ``V_trans`` ``(B, K)``.
        batch: The object samples (ground truth for the oracle ranker, ``points`` for
            ``needs_geometry`` rankers).
        size: Predicted box sides ``(B, 3)`` in metres (``needs_geometry`` rankers).

    Raises:
        UserError: If the ranker needs scores the model does not have, or ground truth the
            batch does not hold.
    """
    b, k = rotations.shape[:2]
    if getattr(ranker, "needs_ground_truth", False):
        from rfmpose.metrics.errors import pose_errors

        if batch is None or "R" not in batch or "t" not in batch or "category" not in batch:
            raise UserError("the oracle ranker needs ground-truth R, t and category in the batch")
        dev = rotations.device

        def rep(v: Any) -> Tensor:
            v = torch.as_tensor(v, device=dev)
            return v[:, None].expand(b, k, *v.shape[1:])

        handle = batch.get("handle_visible", torch.ones(b, dtype=torch.bool))
        rot_err, trans_err = pose_errors(
            rotations, translations, rep(batch["R"]), rep(batch["t"]), rep(batch["category"]), rep(handle)
        )
        rot_scores, trans_scores = -rot_err.float(), -trans_err.float()
    elif getattr(ranker, "needs_geometry", False):
        if size is None:
            raise UserError("the box_fit ranker needs the object size, and this model has no size head "
                            "(train one with model.size_head=mlp, the stage=fm default)")
        if batch is None or "points" not in batch:
            raise UserError("the box_fit ranker needs the observed points in the batch")
        points = torch.as_tensor(batch["points"]).to(rotations)
        rot_scores, trans_scores = ranker.geometric_scores(rotations, translations, points, size.to(rotations))
    elif getattr(ranker, "needs_scores", False):
        if rot_scores is None or trans_scores is None:
            raise UserError(
                "this ranker needs critic values, which a stage=fm model does not have; "
                "use ranker=none or random, or a stage=ppo checkpoint"
            )
    rot_w, trans_w = ranker(rot_scores, trans_scores, keep_ratio, num_candidates=k, batch_size=b)
    return aggregator(rotations, translations, rot_w.to(rotations.device), trans_w.to(rotations.device))
