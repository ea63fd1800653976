"""Estimators of the command line: a checkpoint, a model name or a registered baseline.

:func:`load_estimator` is what ``rfmpose eval`` and ``rfmpose track`` call: a
:class:`rfmpose.PoseEstimator` with the inference settings of the composed config
(:func:`rfmpose.inference.settings.from_config`), or a registered baseline (``baseline:NAME``).
Checkpoint files are read by :mod:`rfmpose.inference.checkpoints`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rfmpose.errors import UserError
from rfmpose.inference.checkpoints import EXPECTED
from rfmpose.inference.settings import from_config

BASELINE_PREFIX = "baseline:"


def _build_baseline(name: str) -> Any:
    from rfmpose import registry

    try:
        est = registry.build("estimator", name)
    except registry.RegistryError as exc:
        raise UserError(f"ckpt={BASELINE_PREFIX}{name}: {exc}") from None
    if not callable(getattr(est, "estimate_samples", None)):
        raise UserError(f"ckpt={BASELINE_PREFIX}{name}: the estimator has no estimate_samples(batch) method "
                        "(the estimator interface's method, called estimate(batch) before rfmpose's model/recipe "
                        "split); see docs/developer/contracts.md")
    if not getattr(est, "name", None):
        est.name = f"baseline: {name}"
    return est


def load_estimator(ckpt: str | Path | None, device: str = "cpu", cfg: Any = None) -> Any:
    """An estimator from ``baseline:NAME`` or a checkpoint path.

    Args:
        ckpt: ``baseline:NAME`` (a registered ``estimator``) or the path of a checkpoint.
        device: Device of the model.
        cfg: The composed config: its inference settings
            (:func:`~rfmpose.inference.settings.from_config`; ground-truth rankers are allowed:
            this is for ``rfmpose eval``) and ``seed``.

    Returns:
        An object with ``estimate_samples(batch) -> {"R", "t"[, "size"]}`` and a ``name``: a
        :class:`rfmpose.PoseEstimator` for a checkpoint.

    Raises:
        UserError: No ckpt, unknown baseline, or a missing / unreadable / corrupt / foreign
            checkpoint, naming the path and what was expected.
    """
    if ckpt is None or str(ckpt).strip() == "":
        raise UserError(f"no checkpoint given: set ckpt=PATH to {EXPECTED}")
    text = str(ckpt)
    settings = from_config(cfg)  # a bad setting is an error for baselines too
    if text.startswith(BASELINE_PREFIX):
        return _build_baseline(text[len(BASELINE_PREFIX):].strip())
    from rfmpose.api import PoseEstimator

    seed = int(cfg.get("seed", 0) or 0) if cfg is not None else 0
    return PoseEstimator.from_checkpoint(text, settings, device=device, seed=seed, evaluation=True)
