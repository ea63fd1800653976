"""``rfmpose eval ckpt=... [data=...]``: run an estimator over a data split and score it.

Writes into ``cfg.run_dir`` (atomically: temp file, then ``os.replace``):

- ``metrics.json``: accuracy at 5°2cm … 10°5cm and mean errors, overall and per category;
  the NOCS-style mAP at those columns (plus IoU25/50/75 when sizes are predicted), per
  category, with the whole AP grid; the resolved config;
- ``predictions.jsonl``: one line per instance with frame and instance ids, category, score,
  predicted and ground-truth R and t, handle visibility, sizes if any and the two errors;
- ``map_curves.png`` (with ``eval.map=true``): the mAP against the 3D IoU, rotation and
  translation thresholds, per category and their mean, as the NOCS code plots them;
- ``confidence.png``, and a ``confidence`` section in ``metrics.json`` (ECE, AUROC, Brier score,
  reliability bins, accuracy-coverage curve), when the model is calibrated (``rfmpose calibrate``);
  each prediction then has its ``confidence``;
- ``nocs_results/results_<scene>_<frame>.pkl`` (with ``eval.nocs_results=true``): one NOCS-format
  result file per image, for the NOCS / SPD / GenPose evaluation scripts (:mod:`rfmpose.metrics.nocs_results`);
- ``candidates.npz`` (with ``eval.save_candidates=true``): each instance's K candidates, their
  scores, what the ranker kept and the cloud, for ``rfmpose view`` (:mod:`rfmpose.viewer.candidates`).

Then prints the tables of :func:`rfmpose.metrics.report.eval_tables` and both paths.

Settings, read from ``cfg.eval`` with these defaults::

    eval:
      split: test        # test | val: which dataloader of the datamodule
      device: cpu        # device of the estimator
      max_batches: null  # stop after this many batches (smoke runs)
      map: true          # also compute the NOCS-style mAP
      strict: false      # < instead of <= at the accuracy thresholds (Omni6DPose)
      size: model        # model | train_mean: the model's sizes, or each category's mean
                         # training size (the baseline of a size head)
      save_candidates: false  # also write candidates.npz (for `rfmpose view`)
      iou: catre         # catre | nocs: the 3D IoU of the mAP (docs/evaluation.md)
      nocs_results: false  # also write nocs_results/ (needs sizes)
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rfmpose.categories import CATEGORIES
from rfmpose.config import int_setting
from rfmpose.errors import UserError
from rfmpose.fileio import json_safe, write_files
from rfmpose.inference.confidence import calibration_metrics, reliability_figure, success_of
from rfmpose.metrics.errors import pose_errors, relative_size_error
from rfmpose.geometry.boxes import IOU_FORMS
from rfmpose.metrics.nocs_map import IOU_CURVE, NocsMAP
from rfmpose.metrics.nocs_results import NOCS_RESULTS_DIR, nocs_result_files
from rfmpose.metrics.pose_accuracy import PoseAccuracy
from rfmpose.metrics.report import eval_tables, map_curves_figure

SIZE_SOURCES = ("model", "train_mean")


@dataclass
class EvalSettings:
    """The settings of ``rfmpose eval`` (config ``eval:``, docs/evaluation.md).

    Attributes:
        split: ``test`` or ``val``.
        device: Torch device of the networks.
        max_batches: Stop after this many batches (None: the whole split).
        map: Also compute the NOCS mAP.
        strict: ``<`` instead of ``<=`` at the thresholds (Omni6DPose's convention).
        size: The sizes of the mAP's boxes: ``model`` (the size head) or ``train_mean`` (each
            category's mean training size).
        iou: The 3D IoU of the mAP: ``catre`` or ``nocs``.
        save_candidates: Also write ``candidates.npz`` (``rfmpose view``).
        nocs_results: Also write NOCS-format result files (needs sizes).

    Raises:
        UserError: A value out of its choices, or of the wrong type, named.
    """

    split: str = "test"
    device: str = "cpu"
    max_batches: int | None = None
    map: bool = True
    strict: bool = False
    size: str = "model"
    iou: str = "catre"
    save_candidates: bool = False
    nocs_results: bool = False

    def __post_init__(self) -> None:
        if self.split not in ("test", "val"):
            raise UserError(f"eval.split={self.split!r}; expected test or val")
        if self.size not in SIZE_SOURCES:
            raise UserError(f"eval.size={self.size!r}; expected one of {', '.join(SIZE_SOURCES)}")
        if self.iou not in IOU_FORMS:
            raise UserError(f"eval.iou={self.iou!r}; expected one of {', '.join(IOU_FORMS)} (docs/evaluation.md, 3D IoU)")
        if self.max_batches is not None:
            self.max_batches = int_setting("eval.max_batches", self.max_batches)
        for key in ("map", "strict", "save_candidates", "nocs_results"):
            if not isinstance(getattr(self, key), bool):
                raise UserError(f"eval.{key}={getattr(self, key)!r}; expected true or false")

    @classmethod
    def from_config(cls, cfg: Any) -> "EvalSettings":
        """The ``eval`` section of a composed config (absent or null keys: the defaults)."""
        import dataclasses

        section = cfg.get("eval", None) or {}
        return cls(**{f.name: section[f.name] for f in dataclasses.fields(cls)
                      if f.name in section and section[f.name] is not None})

METRICS_FILE = "metrics.json"
PREDICTIONS_FILE = "predictions.jsonl"
CONFIDENCE_FIGURE = "confidence.png"
MAP_FIGURE = "map_curves.png"


@dataclass
class EvalResult:
    """What :func:`evaluate` returns: the ``metrics.json`` content (without the config) and
    the per-instance records of ``predictions.jsonl``."""

    metrics: dict[str, Any]
    records: list[dict[str, Any]] = field(default_factory=list)


def _cpu(x: Any, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.as_tensor(x).detach().cpu().to(dtype)


def _listify(x: Any, n: int) -> list[Any]:
    if isinstance(x, torch.Tensor):
        return x.reshape(-1).tolist() if x.ndim else [x.item()] * n
    if isinstance(x, (list, tuple)):
        return list(x)
    return [x] * n


_COLUMNS = ("frame_id", "category", "score", "R_pred", "t_pred", "size_pred", "R_gt", "t_gt",
            "size_gt", "handle_visible", "confidence", "bbox", "gt_bbox")


def _progress_bar(batches: Any, max_batches: int | None, enabled: bool) -> Any:
    """The counter of :func:`evaluate`'s batches (silent for an iterable of unknown length)."""
    from rfmpose.progress import progress

    try:
        total = len(batches)
    except TypeError:
        total, enabled = 0, False
    total = min(total, max_batches) if max_batches is not None else total
    return progress(total, "evaluating", "batch", enabled)


def evaluate(estimator: Any, batches: Iterable[Mapping[str, Any]], max_batches: int | None = None,
             compute_map: bool = True, strict: bool = False, candidates: Any = None,
             progress: bool = False, iou_form: str = "catre") -> EvalResult:
    """Run ``estimator.estimate_samples`` over batches of object samples and score the poses.

    Args:
        estimator: Has ``estimate_samples(batch) -> {"R", "t"[, "size"]}``.
        batches: Collated batches of object samples (a dataloader).
        max_batches: Stop after this many batches.
        compute_map: Also compute the NOCS-style mAP (every frame's instances are gathered
            first, so frames may span batches).
        strict: ``<`` instead of ``≤`` at the accuracy thresholds.
        candidates: A :class:`~rfmpose.viewer.candidates.CandidateRecorder` that records every
            batch's candidates (the estimator is then asked for them), or None.
        progress: Report the batches done and the time left on stderr (:mod:`rfmpose.progress`).
        iou_form: The 3D IoU of the mAP (``catre`` | ``nocs``, :func:`~rfmpose.geometry.boxes.iou_3d`).

    Raises:
        UserError: If the split is empty.
    """
    acc = PoseAccuracy(strict=strict)
    records: list[dict[str, Any]] = []
    cols: dict[str, list[Any]] = {k: [] for k in _COLUMNS}
    bar = _progress_bar(batches, max_batches, progress)
    with torch.no_grad():
        for b, batch in enumerate(batches):
            if max_batches is not None and b >= max_batches:
                break
            if candidates is None:
                out = estimator.estimate_samples(batch)
            else:
                out = estimator.estimate_samples(batch, return_candidates=True)
                candidates.add(out, batch["points"])
            records.extend(_score_batch(out, batch, acc, cols))
            bar.update(1)
    if not records:
        raise UserError("the evaluation split yielded no instances; check data= and eval.split")
    bar.close()
    metrics: dict[str, Any] = {
        "num_instances": len(records),
        "units": {"accuracy": "fraction", "map": "fraction", "rot_err": "degrees", "trans_err": "cm"},
        "accuracy": {"thresholds": [list(t) for t in acc.thresholds], "strict": strict,
                     **acc.summary()},
        "median": {"rot_err": float(np.median([r["rot_err_deg"] for r in records])),
                   "trans_err": float(np.median([r["trans_err_cm"] for r in records]))},
    }
    sized = (all(v is not None for v in cols["size_pred"])
             and all(v is not None for v in cols["size_gt"]))
    if sized:
        metrics["size"] = size_errors(torch.cat(cols["size_pred"]), torch.cat(cols["size_gt"]),
                                      torch.cat(cols["category"]))
    if compute_map:
        metrics["map"] = _map_metrics(cols, sized, iou_form)
    if all("confidence" in r for r in records):
        metrics["confidence"] = _confidence_metrics(records)
    return EvalResult(metrics=metrics, records=records)


def _confidence_metrics(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The ``confidence`` section of ``metrics.json``: how well the records' confidences predict
    their 5°5cm successes (:func:`~rfmpose.inference.confidence.calibration_metrics`)."""
    success = success_of([r["rot_err_deg"] for r in records], [r["trans_err_cm"] for r in records])
    return calibration_metrics([r["confidence"] for r in records], success)


def _score_batch(
    out: Mapping[str, Any], batch: Mapping[str, Any], acc: PoseAccuracy,
    cols: dict[str, list[Any]],
) -> list[dict[str, Any]]:
    """Score one batch's estimate ``out``: update ``acc``, append to ``cols``, return records."""
    r_pred, t_pred = _cpu(out["R"]), _cpu(out["t"])
    r_gt, t_gt = _cpu(batch["R"]), _cpu(batch["t"])
    n = r_gt.shape[0]
    cat = _cpu(batch["category"], torch.long).reshape(-1)
    handle = (_cpu(batch["handle_visible"], torch.bool).reshape(-1)
              if "handle_visible" in batch else torch.ones(n, dtype=torch.bool))
    score = (_cpu(batch["score"]).reshape(-1) if "score" in batch
             else torch.ones(n, dtype=torch.float64))
    size_pred = _cpu(out["size"]) if out.get("size") is not None else None
    size_gt = _cpu(batch["size"]) if batch.get("size") is not None else None
    rot_err, trans_err = pose_errors(r_pred, t_pred, r_gt, t_gt, cat, handle)
    acc.update({"rot_err": rot_err, "trans_err": trans_err}, {"category": cat})

    frame_ids = [str(f) for f in _listify(batch.get("frame_id", ""), n)]
    inst_ids = [int(i) for i in _listify(batch.get("instance_id", -1), n)]
    col = {"frame_id": frame_ids, "category": cat, "score": score, "R_pred": r_pred,
           "t_pred": t_pred, "size_pred": size_pred, "R_gt": r_gt, "t_gt": t_gt,
           "size_gt": size_gt, "handle_visible": handle,
           "confidence": _cpu(out["confidence"]).reshape(-1) if out.get("confidence") is not None else None,
           **{k: _cpu(batch[k], torch.long).reshape(n, 4) if k in batch else None for k in ("bbox", "gt_bbox")}}
    for key in _COLUMNS:
        cols[key].append(col[key])
    return [_record(col, i, inst_ids[i], float(rot_err[i]), float(trans_err[i]))
            for i in range(n)]


def _record(col: Mapping[str, Any], i: int, instance_id: int, rot_err: float,
            trans_err: float) -> dict[str, Any]:
    """The ``predictions.jsonl`` line of instance ``i`` of a batch's columns."""
    rec: dict[str, Any] = {
        "frame_id": col["frame_id"][i],
        "instance_id": instance_id,
        "category": CATEGORIES[int(col["category"][i])],
        "score": float(col["score"][i]),
        "R_pred": col["R_pred"][i].tolist(),
        "t_pred": col["t_pred"][i].tolist(),
        "R_gt": col["R_gt"][i].tolist(),
        "t_gt": col["t_gt"][i].tolist(),
        "handle_visible": bool(col["handle_visible"][i]),
        "rot_err_deg": rot_err,
        "trans_err_cm": trans_err,
    }
    if col["confidence"] is not None:
        rec["confidence"] = float(col["confidence"][i])
    if col["size_pred"] is not None:
        rec["size_pred"] = col["size_pred"][i].tolist()
    if col["size_gt"] is not None:
        rec["size_gt"] = col["size_gt"][i].tolist()
    for key in ("bbox", "gt_bbox"):
        if col[key] is not None:
            rec[key] = col[key][i].tolist()
    return rec


def _map_metrics(cols: Mapping[str, list[Any]], sized: bool, iou_form: str = "catre") -> dict[str, Any]:
    """The ``map`` section of ``metrics.json`` from all batches' columns."""
    frames = [f for part in cols["frame_id"] for f in part]
    cat_all = torch.cat(cols["category"])
    preds = {"frame_id": frames, "category": cat_all, "score": torch.cat(cols["score"]),
             "R": torch.cat(cols["R_pred"]), "t": torch.cat(cols["t_pred"])}
    target = {"frame_id": frames, "category": cat_all, "R": torch.cat(cols["R_gt"]),
              "t": torch.cat(cols["t_gt"]),
              "handle_visible": torch.cat(cols["handle_visible"])}
    if sized:
        preds["size"] = torch.cat(cols["size_pred"])
        target["size"] = torch.cat(cols["size_gt"])
    nocs = NocsMAP(iou_form=iou_form, iou_thresholds=IOU_CURVE)
    nocs.update(preds, target)
    res = nocs.compute()
    summary = nocs.summary(res)
    grid = {"degrees": res["degrees"].tolist(), "shifts_cm": res["shifts"].tolist(),
            "mean_pose_ap": res["mean_pose_ap"].tolist(),
            "pose_ap": {name: res["pose_ap"][c].tolist() for c, name in enumerate(CATEGORIES)}}
    if "iou_ap" in res:
        grid.update(iou_thresholds=res["iou_thresholds"].tolist(), mean_iou_ap=res["mean_iou_ap"].tolist(),
                    iou_ap={name: res["iou_ap"][c].tolist() for c, name in enumerate(CATEGORIES)})
    return {**summary, "num_gt": {name: int(res["num_gt"][c]) for c, name in enumerate(CATEGORIES)},
            "iou_matching": sized, "iou_form": iou_form, "grid": grid}


def size_errors(pred: torch.Tensor, gt: torch.Tensor, category: torch.Tensor) -> dict[str, Any]:
    """Mean relative size error ``mean_i |ŝ_i / s_i − 1|`` over the three sides, per category
    and averaged over the categories present (as the accuracies are)."""
    rel = relative_size_error(pred, gt)
    per = {name: float(rel[category == c].mean()) for c, name in enumerate(CATEGORIES)
           if bool((category == c).any())}
    return {"mean_rel_err": sum(per.values()) / len(per), "per_category_rel_err": per}


class TrainMeanSize:
    """Wraps an estimator: its poses, with each category's mean training size as the size.

    Args:
        estimator: Any estimator (``estimate_samples(batch) -> {"R", "t", ...}``).
        sizes: ``(num_categories, 3)`` metric sizes, NaN for categories without training data.
    """

    def __init__(self, estimator: Any, sizes: torch.Tensor) -> None:
        self.estimator, self.sizes = estimator, sizes
        self.name = f"{getattr(estimator, 'name', None) or 'model'} + train-mean size"

    def estimate_samples(self, batch: Mapping[str, Any], **kwargs: Any) -> dict[str, Any]:
        """The wrapped estimate with ``size`` replaced by the category means."""
        out = dict(self.estimator.estimate_samples(batch, **kwargs))
        cat = torch.as_tensor(batch["category"]).long().cpu()
        size = self.sizes[cat]
        if torch.isnan(size).any():
            missing = sorted({CATEGORIES[int(c)] for c in cat[torch.isnan(size).any(-1)]})
            raise UserError(f"eval.size=train_mean: no training instances of {', '.join(missing)}")
        out["size"] = size
        return out


def train_mean_sizes(cfg: Any) -> torch.Tensor:
    """Per-category mean label size ``(num_categories, 3)`` of ``cfg.data``'s training split."""
    dm = _datamodule(cfg)
    if hasattr(dm, "setup"):
        dm.setup("fit")
    crops = getattr(getattr(dm, "train_set", None), "crops", None)
    if crops is None or "size" not in getattr(crops, "fields", {}):
        raise UserError(f"eval.size=train_mean: data={cfg.data.get('name')} has no training "
                        "split with sizes to average")
    size = torch.as_tensor(crops.fields["size"], dtype=torch.float64).reshape(-1, 3)
    cat = torch.as_tensor(crops.fields["category"]).long().reshape(-1)
    out = torch.full((len(CATEGORIES), 3), float("nan"), dtype=torch.float64)
    for c in range(len(CATEGORIES)):
        if bool((cat == c).any()):
            out[c] = size[cat == c].mean(0)
    return out


def _resolved_config(cfg: Any) -> Any:
    try:
        from omegaconf import DictConfig, OmegaConf
    except ImportError:  # pragma: no cover
        return cfg
    if isinstance(cfg, DictConfig):
        try:
            return OmegaConf.to_container(cfg, resolve=True)
        except Exception:  # an interpolation that cannot resolve: keep it as written
            return OmegaConf.to_container(cfg, resolve=False)
    return cfg


def _datamodule(cfg: Any) -> Any:
    from rfmpose import registry

    spec = cfg.get("data", None)
    if not spec:
        raise UserError("no data set configured: pass data=NAME (e.g. data=synth)")
    try:
        dm = registry.build("datamodule", spec)
    except (registry.RegistryError, TypeError) as exc:
        raise UserError(f"data: {exc}") from None
    if hasattr(dm, "prepare_data"):
        dm.prepare_data()
    return dm


def _dataloader(cfg: Any, split: str) -> Any:
    dm = _datamodule(cfg)
    if hasattr(dm, "setup"):
        dm.setup("test" if split == "test" else "validate")
    return getattr(dm, f"{split}_dataloader")()


def check(cfg: Any) -> None:
    """Refuse bad ``eval`` and inference settings before the run folder is made."""
    from rfmpose.inference.settings import from_config

    EvalSettings.from_config(cfg)
    from_config(cfg)


def run(cfg: Any) -> int:
    """``rfmpose eval``: score ``cfg.ckpt`` on ``cfg.data``'s split; write and print results.

    Raises:
        UserError: No ``ckpt``, no ``run_dir``, a bad checkpoint or data spec, an empty split.
    """
    from rfmpose.inference.loading import load_estimator

    ckpt = cfg.get("ckpt", None)
    if ckpt is None:
        raise UserError(
            "rfmpose eval needs a checkpoint: ckpt=PATH (written by rfmpose fit) or "
            "ckpt=baseline:centroid"
        )
    if cfg.get("run_dir", None) is None:
        raise UserError("run_dir is not set; run eval through the rfmpose CLI or set run_dir=")
    run_dir = Path(str(cfg.run_dir))
    opts = EvalSettings.from_config(cfg)
    estimator = load_estimator(str(ckpt), device=str(opts.device), cfg=cfg)
    candidates = _candidate_recorder(estimator, str(ckpt)) if opts.save_candidates else None
    if opts.size == "train_mean":
        estimator = TrainMeanSize(estimator, train_mean_sizes(cfg))
    loader = _dataloader(cfg, opts.split)
    # Seeded right before the loop, so that runs differing only in what happened before it
    # (eval.size=train_mean reads the training split) sample the same candidates.
    torch.manual_seed(int(cfg.get("seed", 0) or 0))
    result = evaluate(
        estimator,
        loader,
        max_batches=opts.max_batches,
        compute_map=opts.map,
        strict=opts.strict,
        candidates=candidates,
        progress=True,
        iou_form=opts.iou,
    )
    method = getattr(estimator, "name", None) or str(ckpt)
    metrics = {"method": method, "ckpt": str(ckpt), "split": opts.split, **result.metrics,
               "config": _resolved_config(cfg)}
    metrics_path = run_dir / METRICS_FILE
    preds_path = run_dir / PREDICTIONS_FILE
    _write_outputs(cfg, run_dir, result.records, metrics, candidates, opts.nocs_results)
    print(eval_tables(metrics, method))
    med = metrics["median"]
    print(f"\nMedian errors: rotation {med['rot_err']:.2f}°, translation {med['trans_err']:.2f} cm")
    if "confidence" in metrics:
        c = metrics["confidence"]
        print(f"Confidence (of a 5°5cm success): ECE {c['ece']:.3f}, AUROC {c['auroc']:.3f}, mean "
              f"{c['mean_confidence']:.3f} against {c['success_rate']:.3f} successes ({run_dir / CONFIDENCE_FIGURE})")
    print(f"\nmetrics: {metrics_path}")
    print(f"predictions: {preds_path}")
    if candidates is not None:
        print(f"candidates: {run_dir / 'candidates.npz'} (see them: rfmpose view {run_dir})")
    if opts.nocs_results:
        frames = len({r["frame_id"] for r in result.records})
        print(f"NOCS result files: {run_dir / NOCS_RESULTS_DIR} ({frames} images)")
    return 0


def _write_outputs(cfg: Any, run_dir: Path, records: list, metrics: dict, candidates: Any,
                   nocs_results: bool) -> None:
    """``predictions.jsonl``, ``metrics.json``, ``config.yaml`` (and ``candidates.npz``, the
    figures, ``nocs_results/``) as one transaction: a failed write leaves the run folder as it
    was, never half of two runs. Once they are in place, the outputs of an earlier eval that this
    one did not write (``candidates.npz``, a figure, NOCS result files) are removed: the folder
    holds one run. ``nocs_results``: also write the NOCS result files (``eval.nocs_results``).

    Raises:
        UserError: A target that cannot be written, or a write that failed (nothing replaced).
    """
    from rfmpose.rundir import config_text
    from rfmpose.viewer.candidates import CANDIDATES_FILE

    outputs = {run_dir / PREDICTIONS_FILE: "".join(json.dumps(json_safe(r), allow_nan=False) + "\n" for r in records),
               run_dir / METRICS_FILE: json.dumps(json_safe(metrics), indent=2, allow_nan=False) + "\n",
               run_dir / "config.yaml": config_text(cfg)}
    if candidates is not None:
        outputs[run_dir / CANDIDATES_FILE] = candidates.to_bytes()
    if "map" in metrics:
        outputs[run_dir / MAP_FIGURE] = map_curves_figure(metrics["map"], str(metrics.get("method", "")))
    if "confidence" in metrics:
        outputs[run_dir / CONFIDENCE_FIGURE] = reliability_figure(metrics["confidence"], str(metrics.get("method", "")))
    nocs_dir = run_dir / NOCS_RESULTS_DIR
    if nocs_results:
        outputs.update({nocs_dir / name: data for name, data in nocs_result_files(records).items()})
    if (run_dir / METRICS_FILE).exists():
        print(f"note: replacing the results of an earlier eval in {run_dir}", file=sys.stderr)
    try:
        write_files(outputs)
    except OSError as exc:
        raise UserError(f"run_dir={run_dir}: cannot write the results ({exc.strerror or exc}); the folder "
                        "was left as it was") from None
    stale = [run_dir / name for name in (CANDIDATES_FILE, MAP_FIGURE, CONFIDENCE_FIGURE)]
    if nocs_dir.is_dir():  # an earlier run's result files (of frames this run has not written)
        stale += sorted(nocs_dir.glob("results_*.pkl"))
    for path in stale:
        if path not in outputs and (path.is_file() or path.is_symlink()):
            path.unlink()


def _candidate_recorder(estimator: Any, ckpt: str) -> Any:
    """The recorder of ``eval.save_candidates=true``; refuses an estimator without candidates."""
    from rfmpose.viewer.candidates import CandidateRecorder

    model = getattr(estimator, "estimator", estimator)  # TrainMeanSize wraps one
    if not hasattr(model, "ranker") or not hasattr(model, "keep_ratio"):
        raise UserError(f"eval.save_candidates=true: ckpt={ckpt} has no candidates to save (a baseline); "
                        "use a checkpoint of `rfmpose fit`")
    return CandidateRecorder("eval", model.ranker, model.keep_ratio, getattr(model, "model", None))
