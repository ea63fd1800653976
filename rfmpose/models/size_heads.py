"""Size heads: the object's metric bounding-box dimensions from the point feature.

A size head maps the encoder feature ``(B, F)`` to box side lengths ``(B, 3)`` in metres (in the
object frame, the label's ``size``, i.e. NOCS size × scale). It is trained jointly with the flow
in stage 1 (``model.size_head``, loss weight ``loss.size_weight``) and kept frozen in stage 2,
whose rewards say nothing about size.

Interface of the kind ``size_head``: an ``nn.Module`` built with ``feature_dim``; ``forward
(feature) -> size (B, 3)`` (positive, metres) and ``loss(feature, size) -> scalar``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from rfmpose.registry import register


@register("size_head", "mlp")
class MLPSizeHead(nn.Module):
    """An MLP on the point feature predicting log side lengths; loss: L1 in log space.

    Log space makes the error relative (a 1 cm miss on a 5 cm can counts as much as a 6 cm miss
    on a 30 cm laptop), and the exponential keeps sizes positive.

    Args:
        feature_dim: Size of the encoder feature (set by the training module).
        hidden_dim: Width of the two hidden layers.
        prior_size: Side length (m) predicted before training (the output layer starts at zero
            weights and a bias of ``log(prior_size)``).
    """

    def __init__(self, feature_dim: int = 1024, hidden_dim: int = 256, prior_size: float = 0.15) -> None:
        super().__init__()
        if prior_size <= 0:
            raise ValueError(f"prior_size must be > 0 metres, got {prior_size}")
        self.feature_dim = int(feature_dim)
        self.mlp = nn.Sequential(
            nn.Linear(self.feature_dim, hidden_dim), nn.SiLU(),
            nn.Linear(hidden_dim, hidden_dim), nn.SiLU(),
            nn.Linear(hidden_dim, 3),
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.constant_(self.mlp[-1].bias, math.log(prior_size))

    def forward(self, feature: Tensor) -> Tensor:
        """Box side lengths ``(B, 3)`` in metres (log-sizes clamped to 0.05 mm … 150 m, so a
        wild feature cannot overflow to an infinite size)."""
        return self.mlp(feature).clamp(-10.0, 5.0).exp()

    def loss(self, feature: Tensor, size: Tensor) -> Tensor:
        """Mean absolute log-ratio of predicted to true side lengths."""
        log_pred = self.mlp(feature)
        return (log_pred - size.to(log_pred).clamp_min(1e-4).log()).abs().mean()
