"""The velocity network Γθ(x_t, t | O) of the flow (GenPose's ScoreNet layout).

Layout (docs/concepts.md, stage 1)::

    t      → Gaussian Fourier features (128) → Linear 128→128 → act           (time embedding)
    x_t    → Linear D→256 → act → Linear 256→256 → act                        (pose embedding)
    [time (128), pose (256), point feature (F)] → one head per block:
             Linear (128+256+F)→256 → act → Linear 256→block (zero-initialised)

The heads are r1 and r2 (3 numbers each) and τ (3) for the 6D pose vector; for other
parameterisations the rotation block is split into 3-number heads when its size allows, else
it has one head.

The first head layer is linear in the concatenation, so it is stored split into the part that
multiplies the point feature (:attr:`VelocityNet.feature_proj`, with the bias) and the part
that multiplies the time and pose embeddings (:attr:`VelocityNet.state_proj`), the heads side
by side. :meth:`VelocityNet.condition` computes the feature part once per object;
:meth:`VelocityNet.velocity` then evaluates any number of candidates ``(B, K, D)`` per object
at the cost of the small per-candidate layers only. This is the same function as the
concatenated layer, not an approximation.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

_ACTIVATIONS = {"relu": nn.ReLU, "silu": nn.SiLU, "gelu": nn.GELU}


def _activation(name: str) -> nn.Module:
    try:
        return _ACTIVATIONS[name]()
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; expected one of {sorted(_ACTIVATIONS)}") from None


def head_sizes(pose_dim: int, rot_dim: int) -> list[int]:
    """Output sizes of the heads: 3-number rotation heads if ``rot_dim`` is a multiple of 3
    (r1, r2 for the 6D vector), else one rotation head; then one 3-number translation head."""
    if pose_dim - rot_dim != 3:
        raise ValueError(f"pose_dim {pose_dim} must be rot_dim {rot_dim} + 3")
    rot = [3] * (rot_dim // 3) if rot_dim % 3 == 0 else [rot_dim]
    return [*rot, 3]


class GaussianFourierProjection(nn.Module):
    """Fixed random Fourier features of a scalar time: ``[sin(2π W t), cos(2π W t)]``.

    Args:
        embed_dim: Output size (even).
        scale: Standard deviation of the frequencies W.
    """

    def __init__(self, embed_dim: int = 128, scale: float = 16.0) -> None:
        super().__init__()
        if embed_dim % 2:
            raise ValueError(f"embed_dim must be even, got {embed_dim}")
        self.register_buffer("freqs", torch.randn(embed_dim // 2) * scale * 2.0 * math.pi)

    def forward(self, t: Tensor) -> Tensor:
        """``t (...)`` → ``(..., embed_dim)``."""
        proj = t[..., None].to(self.freqs.dtype) * self.freqs
        return torch.cat([proj.sin(), proj.cos()], dim=-1)


class VelocityNet(nn.Module):
    """Γθ(x_t, t | feature): the velocity of the pose vector, conditioned on a point feature.

    Args:
        feature_dim: Size of the encoder's feature.
        pose_dim: Length of the pose vector (9 for the 6D parameterisation).
        rot_dim: Length of its rotation block (6).
        time_embed_dim: Gaussian Fourier features of t (128).
        time_scale: Standard deviation of the Fourier frequencies.
        pose_embed_dim: Width of the pose embedding MLP (256).
        hidden_dim: Width of each head's hidden layer (256).
        activation: ``relu`` (GenPose), ``silu`` or ``gelu``.
    """

    def __init__(
        self,
        feature_dim: int = 1024,
        pose_dim: int = 9,
        rot_dim: int = 6,
        time_embed_dim: int = 128,
        time_scale: float = 16.0,
        pose_embed_dim: int = 256,
        hidden_dim: int = 256,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.feature_dim = int(feature_dim)
        self.pose_dim = int(pose_dim)
        self.hidden_dim = int(hidden_dim)
        self.heads = head_sizes(self.pose_dim, int(rot_dim))
        n = len(self.heads)
        self.time_embed = nn.Sequential(
            GaussianFourierProjection(time_embed_dim, time_scale),
            nn.Linear(time_embed_dim, time_embed_dim),
            _activation(activation),
        )
        self.pose_embed = nn.Sequential(
            nn.Linear(self.pose_dim, pose_embed_dim),
            _activation(activation),
            nn.Linear(pose_embed_dim, pose_embed_dim),
            _activation(activation),
        )
        # First layer of every head, split by what it multiplies (heads side by side).
        self.feature_proj = nn.Linear(self.feature_dim, n * self.hidden_dim)
        self.state_proj = nn.Linear(time_embed_dim + pose_embed_dim, n * self.hidden_dim, bias=False)
        self._init_first_layer(time_embed_dim + pose_embed_dim + self.feature_dim)
        self.act = _activation(activation)
        self.out = nn.ModuleList(nn.Linear(self.hidden_dim, size) for size in self.heads)
        for layer in self.out:
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def _init_first_layer(self, fan_in: int) -> None:
        # Initialise as nn.Linear would initialise the concatenated layer (fan-in of the whole).
        bound = 1.0 / math.sqrt(fan_in)
        for w in (self.feature_proj.weight, self.state_proj.weight, self.feature_proj.bias):
            nn.init.uniform_(w, -bound, bound)

    def condition(self, feature: Tensor) -> Tensor:
        """The feature-dependent part of the first head layer, once per object: ``(B, n·hidden)``."""
        return self.feature_proj(feature)

    def velocity(self, x: Tensor, t: Tensor | float, cond: Tensor) -> Tensor:
        """Velocities of candidates ``x (B, K, D)`` (or ``(B, D)``) at times ``t``.

        Args:
            x: Pose vectors, K candidates per object (or one).
            t: Times broadcastable to ``x.shape[:-1]``.
            cond: :meth:`condition` of the objects' features, ``(B, n·hidden)``.
        """
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device).expand(x.shape[:-1])
        state = torch.cat([self.time_embed(t), self.pose_embed(x)], dim=-1)
        c = cond if x.dim() == 2 else cond.view(cond.shape[0], *([1] * (x.dim() - 2)), -1)
        h = self.act(self.state_proj(state) + c)
        chunks = h.split(self.hidden_dim, dim=-1)
        return torch.cat([layer(chunk) for layer, chunk in zip(self.out, chunks)], dim=-1)

    def forward(self, x: Tensor, t: Tensor | float, feature: Tensor) -> Tensor:
        """``Γθ(x, t | feature)``: ``x (B, [K,] D)``, ``feature (B, F)`` → ``(B, [K,] D)``."""
        return self.velocity(x, t, self.condition(feature))
