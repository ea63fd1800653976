"""``rfmpose calibrate ckpt=CKPT data.root=WORLD``: fit a model's per-estimate confidence.

Runs the model with the inference settings of the config over ``calibrate.split`` of the data
(a world of shapes other than the ones it will be tested on), fits a
:class:`~rfmpose.inference.confidence.Calibrator` of its estimates' candidate features to their
5°5cm successes, and writes into the run folder, as one transaction:

- ``calibrated.ckpt`` (or ``calibrate.output``): the checkpoint with the calibration in it, so
  that every estimate of that file (API, ``predict``, ``eval``, ``track``) has a ``confidence``;
- ``calibration.json``: the calibrator, what it was fitted on and its metrics there (in-sample);
- ``confidence.png``: the reliability diagram and the accuracy-coverage curve, in-sample.

Settings (``configs/config.yaml``, ``calibrate:``): ``split`` (test | val), ``also`` (more data
roots, of the same layout, whose split is pooled with ``data.root``'s: for example a world of the
trained styles and one of styles the model never saw), ``output`` (null: ``RUN/calibrated.ckpt``),
``l2`` (the logistic weights' penalty), ``device``.
"""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path
from typing import Any

from rfmpose.errors import UserError


def _estimates(estimator: Any, loader: Any) -> tuple[Any, Any, Any]:
    """Features ``(M, 9)``, categories ``(M,)`` and 5°5cm successes ``(M,)`` of every object."""
    import torch

    from rfmpose.inference.confidence import success_of
    from rfmpose.metrics.errors import pose_errors
    from rfmpose.progress import progress

    features, categories, successes = [], [], []
    bar = progress(len(loader), "calibrating", "batch") if hasattr(loader, "__len__") else None
    with torch.no_grad():
        for batch in loader:
            out = estimator.estimate_samples(batch, return_candidates=True)
            cat = torch.as_tensor(batch["category"]).reshape(-1).cpu()
            n = len(cat)
            handle = torch.as_tensor(batch.get("handle_visible", torch.ones(n, dtype=torch.bool))).reshape(-1).cpu()
            rot_err, trans_err = pose_errors(out["R"].cpu(), out["t"].cpu(), batch["R"], batch["t"], cat, handle)
            features.append(out["confidence_features"].cpu())
            categories.append(cat)
            successes.append(torch.as_tensor(success_of(rot_err.numpy(), trans_err.numpy())))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    if not features:
        raise UserError("the calibration split yielded no objects; check data.root and calibrate.split")
    return torch.cat(features), torch.cat(categories), torch.cat(successes)


def data_roots(cfg: Any) -> list[str]:
    """``data.root`` and the roots of ``calibrate.also``, in order.

    Raises:
        UserError: ``also`` is not a list of folder paths, or names a missing folder.
    """
    from omegaconf import ListConfig

    also = cfg.calibrate.get("also") or []
    if isinstance(also, str) or not isinstance(also, (list, tuple, ListConfig)):
        raise UserError(f"calibrate.also={also!r}; expected a list of data roots, e.g. calibrate.also=[WORLD]")
    for root in also:
        if not Path(str(root)).is_dir():
            raise UserError(f"calibrate.also: {root} is not a folder; expected a data root of data.root's layout")
    return [str(cfg.data.get("root", "")), *map(str, also)]


def _pooled_estimates(estimator: Any, cfg: Any, split: str) -> tuple[Any, Any, Any]:
    """:func:`_estimates` of ``split`` of every root of :func:`data_roots`, concatenated."""
    import torch
    from omegaconf import OmegaConf

    from rfmpose.tasks.eval import _dataloader

    parts = []
    for root in data_roots(cfg):
        world = OmegaConf.merge(cfg, {"data": {"root": root}})
        parts.append(_estimates(estimator, _dataloader(world, split)))
    return tuple(torch.cat(x) for x in zip(*parts))


def check(cfg: Any) -> None:
    """Refuse a missing checkpoint, a baseline or a bad output before the run folder gets anything."""
    from rfmpose.fileio import check_writable
    from rfmpose.inference.checkpoints import read_checkpoint
    from rfmpose.inference.loading import BASELINE_PREFIX
    from rfmpose.inference.named_models import checkpoint_path

    ckpt = str(cfg.get("ckpt") or "bundled")
    if ckpt.startswith(BASELINE_PREFIX):
        raise UserError(f"ckpt={ckpt}: a baseline has no candidates to rate; calibrate a checkpoint of rfmpose fit")
    read_checkpoint(checkpoint_path(ckpt))
    split = str(cfg.calibrate.split)
    if split not in ("test", "val"):
        raise UserError(f"calibrate.split must be test or val, got {split!r}")
    data_roots(cfg)
    if cfg.calibrate.get("output"):
        check_writable(str(cfg.calibrate.output))


def run(cfg: Any) -> int:
    """``rfmpose calibrate``: fit the confidence of ``cfg.ckpt`` on ``cfg.data``'s split; returns 0.

    Raises:
        UserError: An empty split, a split of only successes or only failures, or outputs that
            cannot be written (nothing is then changed); the CLI runs :func:`check` first.
    """
    import torch

    from rfmpose.cli import config_text
    from rfmpose.fileio import write_files
    from rfmpose.inference.checkpoints import read_checkpoint
    from rfmpose.inference.confidence import Calibrator, calibration_metrics, reliability_figure
    from rfmpose.inference.loading import load_estimator
    from rfmpose.inference.named_models import checkpoint_path
    from rfmpose.inference.settings import from_config

    ckpt = str(cfg.get("ckpt") or "bundled")  # checked before the run folder was made (check)
    opts = cfg.calibrate
    estimator = load_estimator(ckpt, device=str(opts.device), cfg=cfg)
    torch.manual_seed(int(cfg.get("seed", 0) or 0))
    features, category, success = _pooled_estimates(estimator, cfg, str(opts.split))
    roots = data_roots(cfg)
    fitted_on = {"data_root": " + ".join(roots), "split": str(opts.split), "objects": len(success),
                 "settings": from_config(cfg).as_dict(), "seed": int(cfg.get("seed", 0) or 0)}
    calibrator = Calibrator.fit(features, category, success, l2=float(opts.l2), fitted_on=fitted_on)
    metrics = calibration_metrics(calibrator(features, category).tolist(), success.numpy())
    calibrator = Calibrator(calibrator.mean, calibrator.std, calibrator.weights, calibrator.bias,
                            {**fitted_on, "in_sample": {k: metrics[k] for k in ("ece", "auroc", "brier", "success_rate")}})

    run_dir = Path(str(cfg.run_dir))
    output = Path(str(opts.output)) if opts.get("output") else run_dir / "calibrated.ckpt"
    data = read_checkpoint(checkpoint_path(ckpt))
    data["rfmpose"] = {**data["rfmpose"], "confidence": calibrator.as_dict()}
    buffer = io.BytesIO()
    torch.save(data, buffer)
    report = {"ckpt": ckpt, "output": str(output), "calibrator": calibrator.as_dict(), "in_sample": metrics}
    try:
        write_files({output: buffer.getvalue(),
                     run_dir / "calibration.json": json.dumps(report, indent=2, allow_nan=False) + "\n",
                     run_dir / "confidence.png": reliability_figure(metrics, f"{ckpt}, in-sample on {fitted_on['data_root']}"),
                     run_dir / "config.yaml": config_text(cfg)})
    except OSError as exc:
        raise UserError(f"cannot write the calibrated checkpoint or its report ({exc.strerror or exc}); "
                        "nothing was changed") from None
    print(f"calibrated on {len(success)} objects of {fitted_on['data_root']} ({opts.split}): "
          f"{100 * metrics['success_rate']:.1f} % within 5°5cm; in-sample ECE {metrics['ece']:.3f}, "
          f"AUROC {metrics['auroc']:.3f}")
    print(f"wrote {output} (estimates now carry a confidence; measure it with `rfmpose eval ckpt={output} "
          f"data.root=OTHER_WORLD`)")
    print(f"report: {run_dir / 'calibration.json'}", file=sys.stderr)
    return 0
