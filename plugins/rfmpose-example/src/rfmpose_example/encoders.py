"""A small PointNet encoder with max and mean pooling."""

from __future__ import annotations

import torch
from torch import nn


class MiniPointNet(nn.Module):
    """Per-point MLP (3→width→width) then concatenated max- and mean-pooling.

    Args:
        width: Hidden width of the per-point MLP.
        feature_dim: Output feature size.
    """

    def __init__(self, width: int = 64, feature_dim: int = 128) -> None:
        super().__init__()
        self.feature_dim = feature_dim
        self.point_mlp = nn.Sequential(nn.Linear(3, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.head = nn.Linear(2 * width, feature_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Features ``(B, feature_dim)`` of clouds ``(B, N, 3)`` (centred here)."""
        h = self.point_mlp(points - points.mean(dim=1, keepdim=True))
        return self.head(torch.cat([h.amax(dim=1), h.mean(dim=1)], dim=-1))
