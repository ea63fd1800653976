"""What every training recipe shares: the base class of registry kind ``recipe``.

A recipe is a LightningModule registered under its stage name (``rfmpose fit stage=NAME``)::

    from rfmpose.registry import register
    from rfmpose.training.recipe import Recipe

    @register("recipe", "distill")
    class DistillRecipe(Recipe):
        stage = "distill"

        @classmethod
        def from_config(cls, cfg): ...

:class:`Recipe` writes the rest once: validation (the model's estimates with the recipe's
:class:`~rfmpose.inference.settings.InferenceSettings` into the NOCS accuracies of the logs),
the ``checkpoint["rfmpose"]`` entry that inference reads, and the learning-rate schedule
(:func:`lr_factor`). A recipe keeps its model in ``self.net`` (a
:class:`~rfmpose.models.pose_model.PoseModel`); docs/developer/plugins.md has a whole one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import lightning as L

from rfmpose.inference.pipeline import build_component, build_ranker
from rfmpose.inference.settings import InferenceSettings
from rfmpose.training.validation import checkpoint_entry, log_accuracy, validate_batch


def lr_factor(step: int, warmup_steps: int = 0, schedule: str = "exponential",
              decay_rate: float = 0.5, decay_steps: int = 10000, min_lr_ratio: float = 0.0,
              total_steps: int | None = None) -> float:
    """Learning-rate multiplier at optimiser step ``step``: linear warm-up from 1/warmup to 1,
    then ``exponential`` (``decay_rate ** (s / decay_steps)``), ``cosine`` (to ``min_lr_ratio``
    at ``total_steps``) or ``constant``; never below ``min_lr_ratio``. The one schedule of
    every recipe."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    s = step - max(warmup_steps, 0)
    if schedule == "constant":
        return 1.0
    if schedule == "exponential":
        return max(min_lr_ratio, decay_rate ** (s / max(decay_steps, 1)))
    if schedule == "cosine":
        span = max((total_steps or 1) - max(warmup_steps, 0), 1)
        progress = min(1.0, s / span)
        return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
    raise ValueError(f"unknown lr schedule {schedule!r}; expected constant, exponential or cosine")


class Recipe(L.LightningModule):
    """Base class of training recipes (registry kind ``recipe``, one per ``stage=`` name).

    Attributes:
        stage: The stage name, written into checkpoints (``checkpoint["rfmpose"]["stage"]``).
        validation: The :class:`~rfmpose.inference.settings.InferenceSettings` validation runs.
    """

    stage = ""

    @classmethod
    def from_config(cls, cfg: Any) -> "Recipe":
        """The recipe of a composed config (``rfmpose fit stage=NAME``)."""
        raise NotImplementedError(f"{cls.__name__} must implement from_config(cfg)")

    def setup_validation(self, validation: Any) -> InferenceSettings:
        """Validate with ``validation`` (settings, a mapping of them, or None: the defaults)."""
        from rfmpose.metrics.pose_accuracy import PoseAccuracy

        self.validation = InferenceSettings.of(validation)
        self.val_ranker = build_ranker(self.validation.ranker, purpose="training")
        self.val_aggregator = build_component("aggregator", self.validation.aggregator)
        self.val_accuracy = PoseAccuracy()
        return self.validation

    @property
    def validated_net(self) -> Any:
        """The model validation scores (``self.net``; stage 1: its moving average)."""
        return self.net

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        """Accuracy of the model ranked and aggregated as :attr:`validation` says."""
        validate_batch(self, self.validated_net, batch)

    def on_validation_epoch_end(self) -> None:
        """The accuracies and mean errors into the logs."""
        log_accuracy(self, self.val_accuracy)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Mark the checkpoint as an rfmpose checkpoint of this stage, with its model's spec."""
        checkpoint["rfmpose"] = checkpoint_entry(self.stage, self)
