"""A training recipe: stage 1 with the encoder frozen (``rfmpose fit stage=fm_head``).

Robotics users often have a good flow and a few hundred labelled views of their own objects:
adapting only the velocity field and the size head keeps the encoder's features (and the
scorer that reads them) as they were. The recipe is rfmpose's stage-1 recipe with one change,
which is all a recipe plugin needs: a registered :class:`rfmpose.training.recipe.Recipe`
subclass with a ``stage`` name and ``from_config``.
"""

from __future__ import annotations

from typing import Any

from rfmpose.training.fm import FlowMatchingModule


class FrozenEncoderFlow(FlowMatchingModule):
    """Flow matching with the encoder's weights fixed (``stage=fm_head``; start it from a flow
    with ``init_from=RUN/checkpoints/last.ckpt``)."""

    stage = "fm_head"

    @classmethod
    def from_config(cls, cfg: Any) -> "FrozenEncoderFlow":
        """Stage 1's module of the config, with its encoder frozen."""
        module = super().from_config(cfg)
        module.net.encoder.requires_grad_(False)
        return module

    def configure_optimizers(self):
        """Stage 1's optimiser over the parameters that still learn."""
        self.net.encoder.requires_grad_(False)
        return super().configure_optimizers()
