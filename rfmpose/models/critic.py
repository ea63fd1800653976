"""The stage-2 critic: two value heads that score pose candidates for ranking."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from rfmpose.models.scorer import even_stride
from rfmpose.models.velocity import GaussianFourierProjection


class Critic(nn.Module):
    """Two value heads ``V_rot`` and ``V_trans`` on ``(point feature, x_h, t_h)`` and, with
    ``num_points``, the cloud seen from the state's pose.

    A critic that saw only the cloud could not tell the steps of one chain apart, so it gets the
    state ``x_h`` and the time ``t_h`` as well. The global feature is the one the flow samples
    from, so it cannot tell the flow's good candidates from its wrong ones well (a camera seen
    front or back gives the same feature): with ``num_points > 0`` the critic also reads that
    many cloud points mapped into the frame of the pose ``x_h`` decodes to (``local_points``,
    built by :meth:`rfmpose.models.pose_model.PoseModel.critic_values`), through a small
    PointNet (shared per-point MLP, max and mean pooling), the way a box-fit check reads them.

    Args:
        feature_dim: Size of the encoder feature.
        pose_dim: Length of the pose vector.
        hidden_dim: Width of the trunk.
        time_embed_dim: Fourier features of t.
        num_points: Cloud points read in the state's frame (0: the paper's critic, none).
        point_dim: Width of the per-point MLP's output.
    """

    def __init__(self, feature_dim: int, pose_dim: int, hidden_dim: int = 256, time_embed_dim: int = 64,
                 num_points: int = 0, point_dim: int = 128) -> None:
        super().__init__()
        if int(num_points) < 0:
            raise ValueError(f"critic_points must be >= 0 (0: no points), got {num_points}")
        self.num_points = int(num_points)
        self.feature_proj = nn.Linear(feature_dim, hidden_dim)
        self.time_embed = GaussianFourierProjection(time_embed_dim, scale=4.0)
        self.state = nn.Sequential(nn.Linear(pose_dim + time_embed_dim, hidden_dim), nn.SiLU())
        self.trunk = nn.Sequential(
            nn.SiLU(), nn.Linear(hidden_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim), nn.SiLU()
        )
        self.heads = nn.Linear(hidden_dim, 2)
        if self.num_points:
            self.point_net = nn.Sequential(nn.Linear(3, 64), nn.SiLU(), nn.Linear(64, point_dim))
            self.point_proj = nn.Linear(2 * point_dim, hidden_dim)

    def condition(self, feature: Tensor) -> Tensor:
        """Per-object part of the first layer, ``(B, hidden)``."""
        return self.feature_proj(feature)

    def select_points(self, points: Tensor) -> Tensor:
        """The ``num_points`` points ``(B, P, 3)`` of clouds ``(B, N, 3)`` the critic reads: an even
        stride through the cloud (the clouds are random subsamples of the crop), deterministic so
        that every candidate of an object is judged on the same points."""
        return even_stride(points, self.num_points)

    def forward(self, x: Tensor, t: Tensor | float, cond: Tensor, local_points: Tensor | None = None) -> Tensor:
        """Values ``(M, 2)`` = ``[V_rot, V_trans]`` of states ``x (M, D)`` at times ``t`` (``(M,)`` or
        a number), with ``cond`` the rows of :meth:`condition` of their objects ``(M, hidden)`` and,
        when ``num_points > 0``, their objects' selected points in each state's frame
        ``local_points (M, P, 3)`` (scaled by the cloud's mean radius)."""
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device).expand(x.shape[:-1])
        h = self.state(torch.cat([x, self.time_embed(t)], dim=-1)) + cond
        if self.num_points:
            if local_points is None:
                raise ValueError("this critic reads the cloud in each state's frame: pass local_points")
            f = self.point_net(local_points)
            h = h + self.point_proj(torch.cat([f.amax(-2), f.mean(-2)], dim=-1))
        return self.heads(self.trunk(h))
