"""The candidate scorer: a learned ranker of the flow's final candidates (``rfmpose fit stage=scorer``).

A scorer reads the observed cloud in the frame of each candidate pose and returns two scores,
``[s_rot, s_trans]``, higher meaning closer to the true rotation and translation; the ``scorer``
ranker (and ``auto``, when the model has a scorer) keeps the top ρ of each. Interface::

    scores = scorer(local (M, P, 3), half (M, 3))   # → (M, 2)

``local`` holds ``scorer.num_points`` cloud points mapped into each candidate's frame,
``q = Rᵀ(p − t)`` in metres (:func:`candidate_frames`), and ``half`` the half box sides of the
predicted size. Not in the paper: the paper ranks by the PPO critic, which on our data ranks no
better than chance (docs/results.md); a scorer fitted to the frozen flow's own candidates does
(docs/training.md, stage=scorer).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from rfmpose.registry import register


def even_stride(points: Tensor, num_points: int) -> Tensor:
    """``num_points`` points ``(B, P, 3)`` of clouds ``(B, N, 3)`` at an even stride: the clouds are
    random subsamples of the crop, and every candidate of an object is judged on the same points."""
    n = points.shape[1]
    idx = torch.div(torch.arange(num_points, device=points.device) * n, num_points, rounding_mode="floor")
    return points[:, idx]


def candidate_frames(points: Tensor, rotations: Tensor, translations: Tensor, size: Tensor,
                     num_points: int) -> tuple[Tensor, Tensor]:
    """What a scorer reads of candidates ``(B, K, 3, 3)``, ``(B, K, 3)`` of clouds ``(B, N, 3)``
    with predicted box sides ``size (B, 3)``: ``local (B, K, P, 3)`` (the points in each
    candidate's frame) and ``half (B, K, 3)`` (half the sides, at least 1 mm)."""
    p = even_stride(points, num_points)
    local = torch.einsum("bkji,bknj->bkni", rotations, p[:, None] - translations[:, :, None])
    half = (0.5 * size).clamp_min(1e-3)[:, None].expand(-1, rotations.shape[1], -1)
    return local, half


@register("scorer", "frame_pointnet")
class FramePointNetScorer(nn.Module):
    """A small PointNet on the cloud in the candidate's frame.

    Each point is given twice, in decimetres and divided by the half box sides (where it lies
    relative to the predicted box); a shared MLP with layer normalisation, max and mean
    pooling, the half sides, and an MLP to the two scores.

    Args:
        num_points: Cloud points read per candidate.
        width: Output width of the per-point MLP.
        hidden_dim: Width of the head.
    """

    def __init__(self, num_points: int = 128, width: int = 128, hidden_dim: int = 256) -> None:
        super().__init__()
        for name, value in (("num_points", num_points), ("width", width), ("hidden_dim", hidden_dim)):
            if int(value) < 1:
                raise ValueError(f"scorer {name} must be >= 1, got {value}")
        self.num_points = int(num_points)
        self.point = nn.Sequential(nn.Linear(6, 64), nn.LayerNorm(64), nn.ReLU(), nn.Linear(64, int(width)))
        self.head = nn.Sequential(nn.Linear(2 * int(width) + 3, int(hidden_dim)), nn.LayerNorm(int(hidden_dim)),
                                  nn.ReLU(), nn.Linear(int(hidden_dim), int(hidden_dim)), nn.ReLU(),
                                  nn.Linear(int(hidden_dim), 2))

    def forward(self, local: Tensor, half: Tensor) -> Tensor:
        """Scores ``(M, 2)`` = ``[s_rot, s_trans]`` of ``M`` candidates."""
        f = self.point(torch.cat([local * 10.0, local / half[:, None]], dim=-1))
        return self.head(torch.cat([f.amax(1), f.mean(1), half * 10.0], dim=-1))


def listwise_loss(scores: Tensor, errors: Tensor, tau: float) -> Tensor:
    """Cross-entropy of each object's softmax over its candidates' ``scores (B, K)`` against the
    target ``softmax(−errors / τ)``: the scores learn the order of the errors within an object."""
    target = torch.softmax(-errors / float(tau), dim=-1)
    return -(target * torch.log_softmax(scores, dim=-1)).sum(-1).mean()
