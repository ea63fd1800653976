"""What both recipes share around validation and checkpoints: the validation settings of a
config, the NOCS accuracies and size error in the logs, and the checkpoint's ``rfmpose`` entry."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from rfmpose.version import __version__


def log_size_error(module: Any, out: Mapping[str, Tensor], batch: Mapping[str, Any]) -> None:
    """Log ``val/size_rel_err``, the mean relative error of predicted box sides over instances
    (``rfmpose eval`` also reports the per-category average)."""
    if "size" in out and batch.get("size") is not None:
        from rfmpose.metrics.errors import relative_size_error

        rel = relative_size_error(out["size"], batch["size"]).mean()
        module.log("val/size_rel_err", rel, batch_size=batch["points"].shape[0], sync_dist=True)


def validate_batch(module: Any, net: Any, batch: Mapping[str, Any]) -> None:
    """One validation batch of a recipe: ``net``'s estimates with the recipe's validation settings
    (``module.validation``, with its ranker and aggregator built once: ``module.val_ranker``,
    ``module.val_aggregator``) into ``module.val_accuracy``, and the size error in the logs."""
    settings = module.validation.replace(ranker=module.val_ranker, aggregator=module.val_aggregator)
    out = net.estimate(batch, settings)
    module.val_accuracy.update(out, batch)
    log_size_error(module, out, batch)


def log_accuracy(module: Any, accuracy: Any) -> None:
    """Log ``val/5deg2cm`` ... (category-averaged) and the mean errors of a
    :class:`~rfmpose.metrics.pose_accuracy.PoseAccuracy`, then reset it."""
    if int(accuracy.count.sum()) == 0 and not torch.distributed.is_initialized():
        accuracy.reset()
        return
    res = accuracy.compute()
    for i, key in enumerate(accuracy.threshold_keys):
        module.log(f"val/{key}", res["mean_acc"][i].float(), prog_bar=key == "5deg2cm")
    module.log("val/rot_err_deg", res["mean_rot_err"].float())
    module.log("val/trans_err_cm", res["mean_trans_err"].float())
    accuracy.reset()


def checkpoint_entry(stage: str, module: Any) -> dict[str, Any]:
    """The ``checkpoint["rfmpose"]`` entry of a recipe's checkpoint: the stage, the version, the
    model's spec and the training point count (what inference reads)."""
    return {"stage": stage, "version": __version__, "format": 2, "model": module.net.spec,
            "num_points": module.hparams.get("num_points")}
