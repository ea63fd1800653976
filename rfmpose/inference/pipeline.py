"""Ranking and aggregation of K candidate poses: the last step of every estimate.

:func:`build_ranker` and :func:`build_component` are the one place where rankers and
aggregators are built from specs, with the refusal of ground-truth rankers outside evaluation.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from rfmpose.errors import UserError


def build_component(kind: str, spec: Any) -> Any:
    """A registered component of ``kind`` from a spec (name or mapping); anything else (an
    instance, a callable) is returned as it is.

    Raises:
        UserError: An unknown name or bad arguments, naming the kind.
    """
    if not isinstance(spec, (str, Mapping)) and not hasattr(spec, "items"):
        return spec
    from rfmpose.registry import RegistryError, build

    try:
        return build(kind, spec)
    except (RegistryError, TypeError, ValueError) as exc:
        raise UserError(f"{kind}: {exc}") from None


def build_ranker(spec: Any, purpose: str | None = None) -> Any:
    """A ranker from a spec or instance; with ``purpose`` (e.g. ``"prediction"``), one that reads
    ground truth (the ``oracle``) is refused, since only ``rfmpose eval`` ablations may use it.

    Raises:
        UserError: A bad spec, or a ground-truth ranker for ``purpose``.
    """
    ranker = build_component("ranker", spec)
    if purpose is not None and ranks_by(ranker) == "ground_truth":
        raise UserError(f"ranker {spec!r} reads ground truth: it is for `rfmpose eval` ablations only, "
                        f"not for {purpose}")
    return ranker


def ranks_by(ranker: Any) -> str:
    """A ranker's :attr:`~rfmpose.inference.rankers.Ranker.ranks_by` (``nothing`` for an object
    that does not say)."""
    return str(getattr(ranker, "ranks_by", "nothing"))


def score_source(ranker: Any, model: Any) -> str | None:
    """What ``ranker`` ranks ``model``'s candidates by: ``scorer``, ``value``, ``box_fit``,
    ``ground_truth`` or None (it reads no scores)."""
    from rfmpose.inference.rankers import model_scores, resolve_source

    return resolve_source(ranks_by(ranker), model_scores(model))


def reads_learned_scores(ranker: Any, model: Any) -> bool:
    """Whether ``ranker`` reads learned scores of ``model`` (so that sampling must compute them)."""
    return score_source(ranker, model) in ("scorer", "value")


def _oracle_scores(rotations: Tensor, translations: Tensor, batch: Mapping[str, Any] | None) -> tuple[Tensor, Tensor]:
    """Negative true rotation and translation errors ``(B, K)`` of the candidates."""
    if batch is None or "R" not in batch or "t" not in batch or "category" not in batch:
        raise UserError("the oracle ranker needs ground-truth R, t and category in the batch")
    rot_err, trans_err = candidate_errors(rotations, translations, batch)
    return -rot_err, -trans_err


def candidate_errors(rotations: Tensor, translations: Tensor, batch: Mapping[str, Any]) -> tuple[Tensor, Tensor]:
    """True rotation (degrees, symmetry-aware) and translation (cm) errors ``(B, K)`` of candidates
    ``(B, K, 3, 3)``, ``(B, K, 3)`` against the batch's ``R``, ``t``, ``category`` (and
    ``handle_visible``), as float32."""
    from rfmpose.metrics.errors import pose_errors

    b, k = rotations.shape[:2]

    def rep(v: Any) -> Tensor:
        v = torch.as_tensor(v, device=rotations.device)
        return v[:, None].expand(b, k, *v.shape[1:])

    handle = batch.get("handle_visible", torch.ones(b, dtype=torch.bool))
    rot_err, trans_err = pose_errors(rotations, translations, rep(batch["R"]), rep(batch["t"]),
                                     rep(batch["category"]), rep(handle))
    return rot_err.float(), trans_err.float()


def _geometric_scores(ranker: Any, rotations: Tensor, translations: Tensor, batch: Mapping[str, Any] | None,
                      size: Tensor | None) -> tuple[Tensor, Tensor]:
    """Scores of a ``box_fit`` ranker from the observed points and the predicted size."""
    if size is None:
        raise UserError("the box_fit ranker needs the object size, and this model has no size head "
                        "(train one with model.size_head=mlp, the stage=fm default)")
    if batch is None or "points" not in batch:
        raise UserError("the box_fit ranker needs the observed points in the batch")
    points = torch.as_tensor(batch["points"]).to(rotations)
    return ranker.geometric_scores(rotations, translations, points, size.to(rotations))


def learned_scores(ranker: Any, candidates: Mapping[str, Tensor]) -> tuple[Tensor | None, Tensor | None]:
    """The learned ``(rot, trans)`` scores ``(B, K)`` a ranker reads from a
    :meth:`~rfmpose.models.pose_model.PoseModel.sample` output: the scorer's (``s_rot``,
    ``s_trans``) or the critic's values (``v_rot``, ``v_trans``), as
    :func:`~rfmpose.inference.rankers.resolve_source` picks them; (None, None) for a ranker
    that reads neither or when they are absent (:func:`rank_candidates` then says what is missing).
    """
    from rfmpose.inference.rankers import resolve_source

    available = {name for name, key in (("scorer", "s_rot"), ("value", "v_rot")) if key in candidates}
    source = resolve_source(ranks_by(ranker), available)
    prefix = {"scorer": "s", "value": "v"}.get(source)
    if prefix is None or f"{prefix}_rot" not in candidates:
        return None, None
    return candidates[f"{prefix}_rot"], candidates[f"{prefix}_trans"]


#: The error of a ranker whose learned scores the model does not have.
_MISSING = {
    "scorer": "ranker=scorer needs a model with a scorer; fit one with `rfmpose fit stage=scorer "
              "init_from=FM.ckpt` (docs/training.md)",
    "value": "this ranker needs critic values, which a stage=fm model does not have; use ranker=none or "
             "random, or a stage=ppo checkpoint",
}


def rank_candidates(rotations: Tensor, translations: Tensor, ranker: Any, keep_ratio: float,
                    rot_scores: Tensor | None = None, trans_scores: Tensor | None = None,
                    batch: Mapping[str, Any] | None = None,
                    size: Tensor | None = None) -> tuple[Tensor | None, Tensor | None, Tensor, Tensor]:
    """The scores a ranker reads and the keep-weights it returns, for candidates ``(B, K, 3, 3)``
    and ``(B, K, 3)``; arguments as in :func:`rank_and_aggregate`.

    Returns:
        ``(rot_scores, trans_scores, rot_keep, trans_keep)``: the scores ``(B, K)`` the ranker
        ranked by (higher is better; None for a ranker that read none: ``none``, ``random``,
        ``auto`` with nothing to read) and its 0/1 keep-weights ``(B, K)``.

    Raises:
        UserError: As :func:`rank_and_aggregate`.
    """
    from rfmpose.inference.rankers import resolve_source

    b, k = rotations.shape[:2]
    learned = rot_scores is not None and trans_scores is not None
    available = ({"scorer", "value"} if learned else set()) | (
        {"box_fit"} if size is not None and batch is not None and "points" in batch else set())
    source = resolve_source(ranks_by(ranker), available)
    if source == "ground_truth":
        rot_scores, trans_scores = _oracle_scores(rotations, translations, batch)
    elif source == "box_fit":
        rot_scores, trans_scores = _geometric_scores(ranker, rotations, translations, batch, size)
    elif source in _MISSING and not learned:
        raise UserError(_MISSING[source])
    elif source is None:
        rot_scores = trans_scores = None  # ranked without them (`none`, `random`): not what it kept by
    rot_w, trans_w = ranker(rot_scores, trans_scores, keep_ratio, num_candidates=k, batch_size=b)
    return rot_scores, trans_scores, rot_w.to(rotations.device), trans_w.to(rotations.device)


def rank_and_aggregate(rotations: Tensor, translations: Tensor, ranker: Any, aggregator: Any, keep_ratio: float,
                       rot_scores: Tensor | None = None, trans_scores: Tensor | None = None,
                       batch: Mapping[str, Any] | None = None, size: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """One pose per object from candidates ``(B, K, 3, 3)`` and ``(B, K, 3)``.

    Args:
        rotations: Candidate rotations.
        translations: Candidate translations.
        ranker: A ranker; what it reads follows from its ``ranks_by``
            (:class:`~rfmpose.inference.rankers.Ranker`): the learned ``rot_scores`` /
            ``trans_scores``, the negative true errors from ``batch``, or the box fit of
            ``batch["points"]`` and ``size``.
        aggregator: An aggregator.
        keep_ratio: ρ.
        rot_scores: Learned rotation scores ``(B, K)`` (the scorer's or the critic's,
            :func:`learned_scores`), higher is better; None without.
        trans_scores: Learned translation scores ``(B, K)``.
        batch: The object samples.
        size: Predicted box sides ``(B, 3)`` in metres.

    Raises:
        UserError: If the ranker needs scores the model does not have, ground truth the
            batch does not hold, or (``box_fit``) a size or points that are missing.
    """
    _, _, rot_w, trans_w = rank_candidates(rotations, translations, ranker, keep_ratio, rot_scores, trans_scores,
                                           batch, size)
    return aggregator(rotations, translations, rot_w, trans_w)
