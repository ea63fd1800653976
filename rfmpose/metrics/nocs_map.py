"""NOCS-style mean average precision of poses (and of 3D IoU) with detection scores.

Follows ``compute_degree_cm_mAP`` of the NOCS evaluation code, with GenPose's threshold grid:

1. Per frame and class, predictions are taken in score order (highest first; equal scores keep
   their input order). When predicted sizes are given, each prediction is matched to the
   unmatched ground truth of highest 3D IoU with IoU > ``match_iou`` (0.1), and with
   ``use_matches_for_pose`` the predictions and ground truths left unmatched leave both the
   numerator and the denominator of the pose APs. Without predicted sizes there is no IoU
   step: every prediction and ground truth of the frame takes part (this is the case of
   estimators that, like GenPose, predict no size; GenPose matches by 2D box IoU instead).
2. For every ``(d, s)`` of the grid, predictions in score order are greedily matched to the
   unmatched ground truths of the same class, tried by increasing ``θ + shift``, accepting the
   first with ``θ ≤ d`` and ``shift ≤ s``. The ground-truth class and handle flag decide the
   symmetry of ``θ``.
3. Per class, all predictions are sorted by score and the VOC all-point AP is taken (precision
   made non-increasing from the right). A class without ground truth has AP NaN and is left out
   of the mean over classes.

The IoU APs (IoU25/50/75) use the same per-frame greedy matching by IoU (``IoU > threshold``)
and need predicted sizes (and ground-truth ``size``).

The frames are matched inside :meth:`NocsMAP.update`, so all instances of a frame must arrive
in the same ``update`` call; the states are the per-prediction match results (gathered with
``cat``) and per-class ground-truth counts (``sum``), hence exact under DDP and merging.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from rfmpose.categories import CATEGORIES
from rfmpose.geometry.boxes import IOU_FORMS, iou_3d
from rfmpose.metrics.errors import (
    DEFAULT_THRESHOLDS,
    pose_errors,
    symmetric_mask,
    thresholds_key,
)

#: GenPose's rotation grid: 0..45° step 1, plus the 360° sentinel (translation-only curve).
GENPOSE_DEGREES: tuple[float, ...] = tuple(float(d) for d in range(46)) + (360.0,)
#: GenPose's translation grid: 0..10 cm step 0.5, plus the 100 cm sentinel (rotation-only).
GENPOSE_SHIFTS: tuple[float, ...] = tuple(0.5 * i for i in range(21)) + (100.0,)
#: 3D IoU thresholds reported as IoU25, IoU50, IoU75.
IOU_THRESHOLDS: tuple[float, ...] = (0.25, 0.5, 0.75)
#: The IoU curve of NOCS's plots: 0 to 1 in steps of 0.01 (IoU25/50/75 among them).
IOU_CURVE: tuple[float, ...] = tuple(i / 100 for i in range(101))


def iou_key(threshold: float) -> str:
    """Result key of an IoU threshold: ``IoU25`` for 0.25."""
    return f"IoU{round(threshold * 100):d}"


def voc_ap(hits: np.ndarray, scores: np.ndarray, num_gt: int) -> np.ndarray:
    """VOC all-point AP of score-ranked predictions, for many match grids at once.

    Args:
        hits: ``(n, ...)`` bool, whether each prediction is a true positive (per grid cell).
        scores: ``(n,)`` detection scores; sorted descending with a stable sort.
        num_gt: Number of ground truths (the recall denominator).

    Returns:
        ``(...)`` AP; NaN where ``num_gt == 0`` (as the NOCS code's division gives).
    """
    grid = hits.shape[1:]
    if num_gt <= 0:
        return np.full(grid, np.nan)
    if hits.shape[0] == 0:
        return np.zeros(grid)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    h = hits[order].astype(np.float64)
    tp = np.cumsum(h, axis=0)
    rank = np.arange(1, h.shape[0] + 1, dtype=np.float64).reshape((-1,) + (1,) * len(grid))
    precision = tp / rank
    # Non-increasing from the right: the best precision at any later rank.
    precision = np.flip(np.maximum.accumulate(np.flip(precision, 0), axis=0), 0)
    # Recall steps by 1/num_gt exactly at each hit; the final padding step has precision 0.
    return (h * precision).sum(axis=0) / float(num_gt)


def _iou_greedy(overlaps: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """NOCS ``compute_3d_matches`` for one threshold; predictions in rows, in score order.

    Returns ``(pred_match, gt_match)``: the matched index on the other side, or −1.
    """
    n_pred, n_gt = overlaps.shape
    pred_match = -np.ones(n_pred, dtype=np.int64)
    gt_match = -np.ones(n_gt, dtype=np.int64)
    for i in range(n_pred):
        for j in np.argsort(-overlaps[i], kind="stable"):
            if gt_match[j] > -1:
                continue
            iou = overlaps[i, j]
            if iou < threshold:
                break
            if iou > threshold:
                gt_match[j] = i
                pred_match[i] = j
                break
    return pred_match, gt_match


def _pose_greedy(
    rot_err: np.ndarray, trans_err: np.ndarray, degrees: np.ndarray, shifts: np.ndarray
) -> np.ndarray:
    """NOCS ``compute_match_from_degree_cm`` over the whole grid at once.

    Args:
        rot_err, trans_err: ``(n_pred, n_gt)`` errors, predictions in score order.
        degrees, shifts: The grid.

    Returns:
        ``(n_pred, D, S)`` bool, whether each prediction is matched at each grid cell.
    """
    n_pred, n_gt = rot_err.shape
    grid = (len(degrees), len(shifts))
    pred_hit = np.zeros((n_pred,) + grid, dtype=bool)
    if n_pred == 0 or n_gt == 0:
        return pred_hit
    gt_taken = np.zeros((n_gt,) + grid, dtype=bool)
    for i in range(n_pred):
        for j in np.argsort(rot_err[i] + trans_err[i], kind="stable"):
            ok = (rot_err[i, j] <= degrees)[:, None] & (trans_err[i, j] <= shifts)[None, :]
            ok &= ~gt_taken[j] & ~pred_hit[i]
            gt_taken[j] |= ok
            pred_hit[i] |= ok
    return pred_hit


def _keys(ids: Any) -> list[Any]:
    if isinstance(ids, Tensor):
        return ids.reshape(-1).tolist()
    if isinstance(ids, np.ndarray):
        return ids.reshape(-1).tolist()
    return list(ids)


def _np(x: Any, dtype: Any = np.float64) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


class _Instances(NamedTuple):
    """One ``update`` call's predictions (``p_*``) and targets (``g_*``) as numpy arrays."""

    p_frame: list[Any]
    g_frame: list[Any]
    p_cat: np.ndarray
    g_cat: np.ndarray
    p_score: np.ndarray
    p_rot: np.ndarray
    p_t: np.ndarray
    g_rot: np.ndarray
    g_t: np.ndarray
    g_handle: np.ndarray
    p_size: np.ndarray | None
    g_size: np.ndarray | None


def _instances(preds: Mapping[str, Any], target: Mapping[str, Any], sized: bool) -> _Instances:
    """Flatten the inputs of :meth:`NocsMAP.update` (sizes only when ``sized``)."""
    p_frame = _keys(preds["frame_id"])
    g_frame = _keys(target["frame_id"])
    p_cat = _np(preds["category"], np.int64).reshape(-1)
    g_cat = _np(target["category"], np.int64).reshape(-1)
    p_score = _np(preds["score"]).reshape(-1)
    p_rot, p_t = _np(preds["R"]).reshape(-1, 3, 3), _np(preds["t"]).reshape(-1, 3)
    g_rot, g_t = _np(target["R"]).reshape(-1, 3, 3), _np(target["t"]).reshape(-1, 3)
    g_handle = np.broadcast_to(
        _np(target.get("handle_visible", True), bool).reshape(-1), g_cat.shape
    ).copy()
    p_size = _np(preds["size"]).reshape(-1, 3) if sized else None
    g_size = _np(target["size"]).reshape(-1, 3) if sized else None
    return _Instances(p_frame, g_frame, p_cat, g_cat, p_score, p_rot, p_t, g_rot, g_t,
                      g_handle, p_size, g_size)


def _frame_class_groups(
    x: _Instances, num_classes: int
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """``(class, prediction indices, ground-truth indices)`` of every non-empty frame and class.

    Frames come in order of first appearance (predictions first), classes in index order.
    """
    p_by_frame: dict[Any, list[int]] = defaultdict(list)
    g_by_frame: dict[Any, list[int]] = defaultdict(list)
    for i, f in enumerate(x.p_frame):
        p_by_frame[f].append(i)
    for j, f in enumerate(x.g_frame):
        g_by_frame[f].append(j)
    for frame in list(dict.fromkeys(list(p_by_frame) + list(g_by_frame))):
        pf = np.asarray(p_by_frame.get(frame, []), dtype=np.int64)
        gf = np.asarray(g_by_frame.get(frame, []), dtype=np.int64)
        for c in range(num_classes):
            pi = pf[x.p_cat[pf] == c] if len(pf) else pf
            gi = gf[x.g_cat[gf] == c] if len(gf) else gf
            if len(pi) or len(gi):
                yield c, pi, gi


class _Hits:
    """Match results of one ``update`` call, per (frame, class) group, before the states."""

    def __init__(self, num_classes: int) -> None:
        self.pose_score: list[np.ndarray] = []
        self.pose_class: list[np.ndarray] = []
        self.pose_hit: list[np.ndarray] = []
        self.iou_score: list[np.ndarray] = []
        self.iou_class: list[np.ndarray] = []
        self.iou_hit: list[np.ndarray] = []
        self.pose_num_gt = np.zeros(num_classes, dtype=np.int64)
        self.iou_num_gt = np.zeros(num_classes, dtype=np.int64)


class NocsMAP(Metric):
    """NOCS-style pose mAP (and IoU mAP when sizes are predicted) with detection scores.

    ``update(preds, target)``:

    - ``preds``: ``frame_id`` (sequence or tensor), ``category`` ``(P,)``, ``score`` ``(P,)``,
      ``R`` ``(P,3,3)``, ``t`` ``(P,3)`` and optionally ``size`` ``(P,3)`` (metric);
    - ``target``: ``frame_id``, ``category`` ``(G,)``, ``R``, ``t``, ``handle_visible`` and,
      for the IoU step, ``size``.

    ``compute()`` returns ``pose_ap`` ``(C, D, S)``, ``mean_pose_ap`` ``(D, S)``,
    ``degrees`` ``(D,)``, ``shifts`` ``(S,)``, ``num_gt`` ``(C,)`` and, when sizes were given,
    ``iou_ap`` ``(C, I)``, ``mean_iou_ap`` ``(I,)``, ``iou_thresholds`` ``(I,)``. APs are
    fractions in [0, 1]. :meth:`summary` names the usual columns.

    Args:
        degrees: Rotation thresholds of the grid (default GenPose's, with 360° sentinel).
        shifts: Translation thresholds in cm (default GenPose's, with 100 cm sentinel).
        iou_thresholds: IoU thresholds of the IoU APs.
        match_iou: IoU threshold of the matching that precedes the pose APs.
        use_matches_for_pose: Drop predictions and ground truths unmatched at ``match_iou``.
        num_classes: Number of categories.
        symmetry_steps: Rotations about y tried in the IoU of symmetric classes.
        iou_form: ``catre`` or ``nocs``: the 3D IoU of :func:`~rfmpose.geometry.boxes.iou_3d`.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(
        self,
        degrees: Sequence[float] = GENPOSE_DEGREES,
        shifts: Sequence[float] = GENPOSE_SHIFTS,
        iou_thresholds: Sequence[float] = IOU_THRESHOLDS,
        match_iou: float = 0.1,
        use_matches_for_pose: bool = True,
        num_classes: int = len(CATEGORIES),
        symmetry_steps: int = 20,
        iou_form: str = "catre",
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.degrees = np.asarray(degrees, dtype=np.float64)
        self.shifts = np.asarray(shifts, dtype=np.float64)
        self.iou_thresholds = np.asarray(iou_thresholds, dtype=np.float64)
        self.match_iou = float(match_iou)
        self.use_matches_for_pose = bool(use_matches_for_pose)
        self.num_classes = int(num_classes)
        self.symmetry_steps = int(symmetry_steps)
        if iou_form not in IOU_FORMS:
            raise ValueError(f"NocsMAP: iou_form={iou_form!r}; expected one of {', '.join(IOU_FORMS)}")
        self.iou_form = iou_form
        c = self.num_classes
        self.add_state("pose_score", [], dist_reduce_fx="cat")
        self.add_state("pose_class", [], dist_reduce_fx="cat")
        self.add_state("pose_hit", [], dist_reduce_fx="cat")
        self.add_state("pose_num_gt", torch.zeros(c, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("iou_score", [], dist_reduce_fx="cat")
        self.add_state("iou_class", [], dist_reduce_fx="cat")
        self.add_state("iou_hit", [], dist_reduce_fx="cat")
        self.add_state("iou_num_gt", torch.zeros(c, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("sized_updates", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    # -- update --------------------------------------------------------------------------------
    def update(  # type: ignore[override]
        self, preds: Mapping[str, Any], target: Mapping[str, Any]
    ) -> None:
        """Match the predictions of whole frames to their ground truths and record the hits."""
        sized = preds.get("size") is not None
        if sized and target.get("size") is None:
            raise ValueError("NocsMAP: predictions have 'size' but the targets do not")
        x = _instances(preds, target, sized)
        for name, n, ref in (("predictions", len(x.p_frame), len(x.p_cat)),
                             ("targets", len(x.g_frame), len(x.g_cat))):
            if n != ref:
                raise ValueError(f"NocsMAP: {n} frame ids for {ref} {name}")
        if len(x.g_cat) and (x.g_cat.min() < 0 or x.g_cat.max() >= self.num_classes):
            raise ValueError(f"NocsMAP: target category out of range: {x.g_cat.tolist()}")
        hits = _Hits(self.num_classes)
        for c, pi, gi in _frame_class_groups(x, self.num_classes):
            self._match_group(x, c, pi, gi, hits)
        self._append_states(hits, sized)

    def _match_group(self, x: _Instances, c: int, pi: np.ndarray, gi: np.ndarray,
                     hits: _Hits) -> None:
        """Match one frame's predictions ``pi`` of class ``c`` to its ground truths ``gi``."""
        pi = pi[np.argsort(-x.p_score[pi], kind="stable")]
        if x.p_size is not None:
            overlaps = self._overlaps(x.p_rot[pi], x.p_t[pi], x.p_size[pi], x.g_rot[gi],
                                      x.g_t[gi], x.g_size[gi], c, x.g_handle[gi])
            iou_hit = np.zeros((len(pi), len(self.iou_thresholds)), dtype=bool)
            for k, th in enumerate(self.iou_thresholds):
                iou_hit[:, k] = _iou_greedy(overlaps, th)[0] > -1
            hits.iou_score.append(x.p_score[pi])
            hits.iou_class.append(np.full(len(pi), c, dtype=np.int64))
            hits.iou_hit.append(iou_hit)
            hits.iou_num_gt[c] += len(gi)
            if self.use_matches_for_pose:
                pm, gm = _iou_greedy(overlaps, self.match_iou)
                pi, gi = pi[pm > -1], gi[gm > -1]
        rot_err, trans_err = self._errors(pi, gi, x.p_rot, x.p_t, x.g_rot, x.g_t, c, x.g_handle)
        hits.pose_score.append(x.p_score[pi])
        hits.pose_class.append(np.full(len(pi), c, dtype=np.int64))
        hits.pose_hit.append(_pose_greedy(rot_err, trans_err, self.degrees, self.shifts))
        hits.pose_num_gt[c] += len(gi)

    def _append_states(self, hits: _Hits, sized: bool) -> None:
        """Append one ``update`` call's match results to the metric states."""
        dev = self.pose_num_gt.device
        grid = (len(self.degrees), len(self.shifts))
        self.pose_score.append(
            torch.as_tensor(_cat(hits.pose_score, (0,), np.float64), device=dev))
        self.pose_class.append(torch.as_tensor(_cat(hits.pose_class, (0,), np.int64), device=dev))
        self.pose_hit.append(
            torch.as_tensor(_cat(hits.pose_hit, (0,) + grid, bool).astype(np.uint8), device=dev)
        )
        self.pose_num_gt += torch.as_tensor(hits.pose_num_gt, device=dev)
        if sized:
            n_iou = len(self.iou_thresholds)
            self.iou_score.append(
                torch.as_tensor(_cat(hits.iou_score, (0,), np.float64), device=dev))
            self.iou_class.append(
                torch.as_tensor(_cat(hits.iou_class, (0,), np.int64), device=dev))
            self.iou_hit.append(
                torch.as_tensor(_cat(hits.iou_hit, (0, n_iou), bool).astype(np.uint8), device=dev)
            )
            self.iou_num_gt += torch.as_tensor(hits.iou_num_gt, device=dev)
            self.sized_updates += 1

    def _overlaps(self, p_rot, p_t, p_size, g_rot, g_t, g_size, c, g_handle) -> np.ndarray:
        n_p, n_g = len(p_rot), len(g_rot)
        if n_p == 0 or n_g == 0:
            return np.zeros((n_p, n_g))
        sym = symmetric_mask(np.full(n_g, c), g_handle)[None, :].expand(n_p, n_g)
        t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
        iou = iou_3d(
            t(p_rot)[:, None], t(p_t)[:, None], t(p_size)[:, None],
            t(g_rot)[None], t(g_t)[None], t(g_size)[None],
            symmetric=sym, symmetry_steps=self.symmetry_steps, form=self.iou_form,
        )
        return iou.numpy()

    @staticmethod
    def _errors(pi, gi, p_rot, p_t, g_rot, g_t, c, g_handle) -> tuple[np.ndarray, np.ndarray]:
        n_p, n_g = len(pi), len(gi)
        if n_p == 0 or n_g == 0:
            return np.zeros((n_p, n_g)), np.zeros((n_p, n_g))
        shape = (n_p, n_g)
        rot, trans = pose_errors(
            np.broadcast_to(p_rot[pi][:, None], shape + (3, 3)),
            np.broadcast_to(p_t[pi][:, None], shape + (3,)),
            np.broadcast_to(g_rot[gi][None], shape + (3, 3)),
            np.broadcast_to(g_t[gi][None], shape + (3,)),
            np.full(shape, c),
            np.broadcast_to(g_handle[gi][None], shape),
        )
        return rot, trans

    # -- compute -------------------------------------------------------------------------------
    def compute(self) -> dict[str, Tensor]:
        """Per-class and mean APs on the grid (and at the IoU thresholds when sized)."""
        out: dict[str, Tensor] = {}
        grid = (len(self.degrees), len(self.shifts))
        score = _state(self.pose_score, np.float64, (0,))
        cls = _state(self.pose_class, np.int64, (0,))
        hit = _state(self.pose_hit, bool, (0,) + grid)
        num_gt = self.pose_num_gt.cpu().numpy()
        ap = np.stack([voc_ap(hit[cls == c], score[cls == c], int(num_gt[c]))
                       for c in range(self.num_classes)])
        out["pose_ap"] = torch.as_tensor(ap)
        out["mean_pose_ap"] = torch.as_tensor(_nanmean_classes(ap, num_gt))
        out["degrees"] = torch.as_tensor(self.degrees)
        out["shifts"] = torch.as_tensor(self.shifts)
        out["num_gt"] = self.pose_num_gt.clone()
        if int(self.sized_updates) > 0:
            n_iou = len(self.iou_thresholds)
            score = _state(self.iou_score, np.float64, (0,))
            cls = _state(self.iou_class, np.int64, (0,))
            hit = _state(self.iou_hit, bool, (0, n_iou))
            igt = self.iou_num_gt.cpu().numpy()
            iap = np.stack([voc_ap(hit[cls == c], score[cls == c], int(igt[c]))
                            for c in range(self.num_classes)])
            out["iou_ap"] = torch.as_tensor(iap)
            out["mean_iou_ap"] = torch.as_tensor(_nanmean_classes(iap, igt))
            out["iou_thresholds"] = torch.as_tensor(self.iou_thresholds)
        return out

    def summary(
        self,
        result: Mapping[str, Tensor] | None = None,
        thresholds: Sequence[Sequence[float]] = DEFAULT_THRESHOLDS,
        categories: Sequence[str] = CATEGORIES,
    ) -> dict[str, Any]:
        """APs at named columns: ``{"mean": {"5deg2cm": ap, ..., "IoU50": ap}, "per_category":
        {name: {...}}}`` (floats, NaN for classes without ground truth).

        Raises:
            ValueError: If a threshold is not on the grid.
        """
        res = self.compute() if result is None else result
        ap, mean = res["pose_ap"].numpy(), res["mean_pose_ap"].numpy()
        cols: list[tuple[str, Any]] = []
        for d, s in thresholds:
            di = np.flatnonzero(np.isclose(self.degrees, d))
            si = np.flatnonzero(np.isclose(self.shifts, s))
            if not len(di) or not len(si):
                raise ValueError(f"threshold {d}°, {s} cm is not on the mAP grid")
            cols.append((thresholds_key(d, s), (slice(None), di[0], si[0])))
        named_mean = {k: float(mean[idx[1:]]) for k, idx in cols}
        per_cat = {name: {k: float(ap[(c,) + idx[1:]]) for k, idx in cols}
                   for c, name in enumerate(categories[: self.num_classes])}
        if "iou_ap" in res:
            for i, th in enumerate(res["iou_thresholds"].tolist()):
                if not np.isclose(th, IOU_THRESHOLDS).any():
                    continue  # a point of a curve (IOU_CURVE), not a named column
                named_mean[iou_key(th)] = float(res["mean_iou_ap"][i])
                for c, name in enumerate(categories[: self.num_classes]):
                    per_cat[name][iou_key(th)] = float(res["iou_ap"][c, i])
        return {"mean": named_mean, "per_category": per_cat}


def _cat(parts: list[np.ndarray], empty_shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    if not parts:
        return np.zeros(empty_shape, dtype=dtype)
    return np.concatenate([np.asarray(p, dtype=dtype).reshape((-1,) + empty_shape[1:])
                           for p in parts], 0)


def _state(value: Any, dtype: Any, empty_shape: tuple[int, ...]) -> np.ndarray:
    if isinstance(value, list) and not value:
        return np.zeros(empty_shape, dtype=dtype)
    return dim_zero_cat(value).cpu().numpy().astype(dtype).reshape((-1,) + empty_shape[1:])


def _nanmean_classes(ap: np.ndarray, num_gt: np.ndarray) -> np.ndarray:
    present = num_gt > 0
    if not present.any():
        return np.full(ap.shape[1:], np.nan)
    return ap[present].mean(axis=0)
