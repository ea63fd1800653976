"""Point-cloud encoders: ``forward(points (B, N, 3)) -> (B, feature_dim)``.

Both encoders subtract the observed centroid first (the pose vector's translation block is
relative to it), so the feature is invariant to a translation of the cloud.

* ``pointnet2``: PointNet++ multi-scale grouping in GenPose's "light" setting (4 levels,
  512/256/128 centres, radii (0.02, 0.04)/(0.04, 0.08)/(0.08, 0.16) m, 16/32 neighbours,
  group-all last level, 1024-D). Farthest point sampling and ball query are plain torch, so
  the CPU and CUDA code paths are the same.
* ``pointnet``: plain PointNet, 3 → 64 → 128 → 1024 with a max-pool (the CPU default).

How ``pointnet2`` is made fast (all exact rewrites of the textbook computation, see
``tests/models/test_encoders.py``):

* One distance matrix per level (``torch.cdist``, ``(B, N, N)``, no grad) serves both
  farthest point sampling (each iteration is a row gather, a minimum and an argmax) and the
  ball query of that level (its rows at the sampled centres).
* One ``topk`` per level serves both radii of the level: the 32 nearest neighbours sorted by
  distance; the 16-neighbour branch takes the first 16. Neighbours outside the radius are
  replaced by the nearest one (the centre itself), as the CUDA ball query pads with its first
  hit. Unlike the CUDA op, which takes the first hits in index order, this takes the nearest
  hits, which makes the encoder invariant to the order of the points.
* The first layer of every shared MLP is linear in ``[(p_j − c)/r, f_j]``, so it is applied
  once per point and gathered afterwards, instead of once per (centre, neighbour) pair:
  ``W·[(p_j − c)/r, f_j] = (W_p p_j/r + W_f f_j) − W_p c/r``.
* Shared MLPs are ``nn.Linear`` on channels-last tensors (one big matmul each); no batch
  norm, which on this CPU cost ~35% more and is not needed at these depths. The pooling is
  ``max(dim).values`` under autograd (its backward scatters to the arg-max; ``amax``'s
  mask-building backward cost ~20% of a training step) and ``amax`` without (~6x faster
  forward).
* ``chunk_size`` encodes a large batch a few clouds at a time (same result, less memory
  churn on a CPU).

Farthest point sampling starts from the point farthest from the centroid (not from index 0),
so the sampled set does not depend on the order of the points either.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from rfmpose.registry import register

#: GenPose's ``ClsMSG_CFG_Light``.
LIGHT_NPOINTS: tuple[int | None, ...] = (512, 256, 128, None)
LIGHT_RADII: tuple[tuple[float, float] | None, ...] = ((0.02, 0.04), (0.04, 0.08), (0.08, 0.16), None)
LIGHT_NSAMPLES: tuple[tuple[int, int] | None, ...] = ((16, 32), (16, 32), (16, 32), None)
LIGHT_MLPS: tuple[tuple[tuple[int, ...], ...], ...] = (
    ((16, 16, 32), (32, 32, 64)),
    ((64, 64, 128), (64, 96, 128)),
    ((128, 196, 256), (128, 196, 256)),
    ((256, 256, 512), (256, 384, 512)),
)


def _check_points(points: Tensor) -> None:
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")


def pairwise_distance(a: Tensor, b: Tensor) -> Tensor:
    """Euclidean distances ``(B, M, N)`` between ``a (B, M, 3)`` and ``b (B, N, 3)``."""
    return torch.cdist(a, b)


def farthest_point_sample(xyz: Tensor, num_samples: int, dist: Tensor | None = None) -> Tensor:
    """Indices ``(B, num_samples)`` of iterative farthest point sampling.

    Starts at the point farthest from the centroid of each cloud, so that the result depends
    on the set of points and not on their order.

    Args:
        xyz: ``(B, N, 3)`` points.
        num_samples: How many to pick (≤ N).
        dist: Optional precomputed ``pairwise_distance(xyz, xyz)``; computed here if None.
    """
    b, n, _ = xyz.shape
    if num_samples > n:
        raise ValueError(f"cannot sample {num_samples} of {n} points")
    with torch.no_grad():
        if dist is None:
            dist = pairwise_distance(xyz, xyz)
        flat = dist.reshape(b * n, n)
        offset = torch.arange(b, device=xyz.device) * n
        centred = xyz - xyz.mean(1, keepdim=True)
        farthest = (centred * centred).sum(-1).argmax(-1)
        picked = []
        nearest = torch.full((b, n), float("inf"), dtype=xyz.dtype, device=xyz.device)
        for _ in range(num_samples):
            picked.append(farthest)
            torch.minimum(nearest, flat.index_select(0, farthest + offset), out=nearest)
            farthest = nearest.argmax(-1)
    return torch.stack(picked, dim=1)


def ball_query(dist_to_centres: Tensor, radius: float, nearest: Tensor, k: int) -> Tensor:
    """Neighbour indices ``(B, S, k)`` within ``radius`` of each centre, padded with the nearest.

    Args:
        dist_to_centres: ``(B, S, N)`` distances from the centres to all points.
        radius: Ball radius.
        nearest: ``(B, S, K ≥ k)`` indices of the K nearest points, nearest first.
        k: Neighbours to return.
    """
    idx = nearest[..., :k]
    d = dist_to_centres.gather(-1, idx)
    return torch.where(d > radius, idx[..., :1], idx)


def gather_points(values: Tensor, idx: Tensor) -> Tensor:
    """``values (B, N, C)`` at ``idx (B, ...)`` → ``(B, ..., C)``."""
    b, n, c = values.shape
    offset = (torch.arange(b, device=idx.device) * n).view(b, *([1] * (idx.dim() - 1)))
    flat = (idx + offset).reshape(-1)
    return values.reshape(b * n, c).index_select(0, flat).view(*idx.shape, c)


class SharedMLP(nn.Module):
    """A point-wise MLP whose first layer takes ``[(p − c)/r, f]`` and is applied per point.

    Args:
        in_features: Channels of the point features ``f`` (0 for xyz only).
        widths: Output widths of the layers.
    """

    def __init__(self, in_features: int, widths: Sequence[int]) -> None:
        super().__init__()
        widths = [int(w) for w in widths]
        self.first = nn.Linear(3 + in_features, widths[0])
        self.rest = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.out_features = widths[-1]

    def first_per_point(self, xyz: Tensor, features: Tensor | None, scale: float) -> Tensor:
        """The first layer's linear part for every point, bias excluded: ``(B, N, w0)``."""
        w = self.first.weight
        out = (xyz * scale) @ w[:, :3].t()
        if features is not None:
            out = out + features @ w[:, 3:].t()
        return out

    def finish(self, pre: Tensor, centre_term: Tensor | None) -> Tensor:
        """Complete the MLP from gathered first-layer values ``(..., K, w0)``; max over K."""
        h = pre + self.first.bias if centre_term is None else pre - centre_term + self.first.bias
        h = torch.relu_(h)
        for layer in self.rest:
            h = torch.relu_(layer(h))
        # max(dim) backward scatters to the arg-max; amax is faster without autograd.
        return h.max(dim=-2).values if h.requires_grad else h.amax(dim=-2)


class SetAbstractionMSG(nn.Module):
    """One multi-scale set-abstraction level (or a group-all level if ``num_centres`` is None)."""

    def __init__(
        self,
        num_centres: int | None,
        radii: Sequence[float] | None,
        nsamples: Sequence[int] | None,
        in_features: int,
        mlps: Sequence[Sequence[int]],
        normalize_xyz: bool = True,
    ) -> None:
        super().__init__()
        self.num_centres = num_centres
        self.group_all = num_centres is None
        if self.group_all:
            self.radii: tuple[float, ...] = tuple(1.0 for _ in mlps)
            self.nsamples: tuple[int, ...] = ()
        else:
            if radii is None or nsamples is None or not (len(radii) == len(nsamples) == len(mlps)):
                raise ValueError("radii, nsamples and mlps must have one entry per scale")
            self.radii = tuple(float(r) for r in radii)
            self.nsamples = tuple(int(k) for k in nsamples)
        self.normalize_xyz = normalize_xyz
        self.mlps = nn.ModuleList(SharedMLP(in_features, w) for w in mlps)
        self.out_features = sum(m.out_features for m in self.mlps)

    def forward(self, xyz: Tensor, features: Tensor | None) -> tuple[Tensor | None, Tensor]:
        """``xyz (B, N, 3)``, ``features (B, N, C) | None`` → centres ``(B, S, 3)``, ``(B, S, C')``."""
        if self.group_all:
            outs = [m.finish(m.first_per_point(xyz, features, 1.0), None) for m in self.mlps]
            return None, torch.cat(outs, dim=-1)
        with torch.no_grad():
            dist = pairwise_distance(xyz, xyz)
            # Clouds smaller than the level's centre count keep all their points.
            centre_idx = farthest_point_sample(xyz, min(self.num_centres, xyz.shape[1]), dist)
            d_c = dist.gather(1, centre_idx[..., None].expand(-1, -1, dist.shape[-1]))
            nearest = d_c.topk(max(self.nsamples), dim=-1, largest=False, sorted=True).indices
            groups = [ball_query(d_c, r, nearest, k) for r, k in zip(self.radii, self.nsamples)]
        centres = gather_points(xyz, centre_idx)
        outs = []
        for mlp, r, idx in zip(self.mlps, self.radii, groups):
            scale = 1.0 / r if self.normalize_xyz else 1.0
            per_point = mlp.first_per_point(xyz, features, scale)
            centre_term = (centres * scale) @ mlp.first.weight[:, :3].t()
            outs.append(mlp.finish(gather_points(per_point, idx), centre_term[:, :, None]))
        return centres, torch.cat(outs, dim=-1)


@register("encoder", "pointnet2", aliases=("pointnet2_msg",))
class PointNet2MSG(nn.Module):
    """PointNet++ MSG encoder (GenPose light setting by default), pure torch.

    Args:
        num_centres: Centres per abstraction level; None for the group-all last level.
        radii: Ball radii (metres) per level (None for group-all).
        nsamples: Neighbours per radius per level.
        mlps: Shared-MLP widths per scale per level.
        normalize_xyz: Divide relative neighbour coordinates by the ball radius.
        chunk_size: Encode at most this many clouds at a time (None: the whole batch). The
            result does not change; on a CPU, chunks of ~8 keep the intermediate tensors in
            reused memory and run faster than one large batch.
    """

    def __init__(
        self,
        num_centres: Sequence[int | None] = LIGHT_NPOINTS,
        radii: Sequence[Sequence[float] | None] = LIGHT_RADII,
        nsamples: Sequence[Sequence[int] | None] = LIGHT_NSAMPLES,
        mlps: Sequence[Sequence[Sequence[int]]] = LIGHT_MLPS,
        normalize_xyz: bool = True,
        chunk_size: int | None = None,
    ) -> None:
        super().__init__()
        if chunk_size is not None and chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 or None, got {chunk_size}")
        self.chunk_size = chunk_size
        if not (len(num_centres) == len(radii) == len(nsamples) == len(mlps)):
            raise ValueError("num_centres, radii, nsamples and mlps need one entry per level")
        levels = []
        channels = 0
        for s, r, k, m in zip(num_centres, radii, nsamples, mlps):
            level = SetAbstractionMSG(s, r, k, channels, m, normalize_xyz)
            levels.append(level)
            channels = level.out_features
        if not levels[-1].group_all:
            raise ValueError("the last level must be group-all (num_centres None)")
        self.levels = nn.ModuleList(levels)
        self.feature_dim = channels

    def forward(self, points: Tensor) -> Tensor:
        """Global features ``(B, feature_dim)`` of clouds ``(B, N, 3)``."""
        _check_points(points)
        if self.chunk_size is not None and points.shape[0] > self.chunk_size:
            return torch.cat([self._encode(c) for c in points.split(self.chunk_size)], dim=0)
        return self._encode(points)

    def _encode(self, points: Tensor) -> Tensor:
        xyz = points - points.mean(1, keepdim=True)
        features = None
        for level in self.levels:
            new_xyz, features = level(xyz, features)
            xyz = new_xyz if new_xyz is not None else xyz
        return features


@register("encoder", "pointnet")
class PointNet(nn.Module):
    """Plain PointNet: per-point MLP then a max-pool.

    Args:
        widths: Layer widths; the last is ``feature_dim``.
        input_scale: Centred coordinates are multiplied by this (10 = per decimetre, the
            scale of the pose vector's translation block) so the inputs are O(1).
    """

    def __init__(self, widths: Sequence[int] = (64, 128, 1024), input_scale: float = 10.0) -> None:
        super().__init__()
        dims = [3, *[int(w) for w in widths]]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.input_scale = float(input_scale)
        self.feature_dim = dims[-1]

    def forward(self, points: Tensor) -> Tensor:
        """Global features ``(B, feature_dim)`` of clouds ``(B, N, 3)``."""
        _check_points(points)
        h = (points - points.mean(1, keepdim=True)) * self.input_scale
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < len(self.layers) - 1:
                h = torch.relu_(h)
        return h.amax(dim=1)


def _mlp(dims: Sequence[int], norm_last: bool = True) -> nn.Sequential:
    """Per-point ``Linear → LayerNorm → ReLU`` stack on channels-last tensors."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if norm_last or i < len(dims) - 2:
            layers += [nn.LayerNorm(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


@register("encoder", "pcn", aliases=("pointnet_deep",))
class PCNEncoder(nn.Module):
    """Deeper PointNet with normalisation: the two-stage encoder of PCN (Yuan et al., 2018).

    A per-point MLP and a max-pool give a first global feature, which is concatenated to every
    point's feature before a second per-point MLP and max-pool, so each point's last layers
    see the whole shape. Hidden layers are ``Linear → LayerNorm → ReLU`` (LayerNorm, not batch
    norm: a point's feature does not depend on the other clouds of the batch, and the EMA
    weights need no running statistics).

    Args:
        first: Widths of the first per-point MLP (3 → ...).
        second: Widths of the second per-point MLP (2 × first[-1] → ...); the last is
            ``feature_dim``.
        input_scale: Centred coordinates are multiplied by this (as ``pointnet``).
    """

    def __init__(self, first: Sequence[int] = (64, 128), second: Sequence[int] = (256, 1024),
                 input_scale: float = 10.0) -> None:
        super().__init__()
        first, second = [int(w) for w in first], [int(w) for w in second]
        if not first or not second:
            raise ValueError("pcn needs at least one width in first and in second")
        self.first = _mlp([3, *first], norm_last=False)
        self.second = _mlp([2 * first[-1], *second], norm_last=False)
        self.input_scale = float(input_scale)
        self.feature_dim = second[-1]

    def forward(self, points: Tensor) -> Tensor:
        """Global features ``(B, feature_dim)`` of clouds ``(B, N, 3)``."""
        _check_points(points)
        h = self.first((points - points.mean(1, keepdim=True)) * self.input_scale)
        g = h.amax(dim=1, keepdim=True).expand_as(h)
        return self.second(torch.cat([h, g], dim=-1)).amax(dim=1)


def knn(features: Tensor, k: int) -> Tensor:
    """Indices ``(B, N, k)`` of the k nearest points of each point (itself first)."""
    with torch.no_grad():
        return torch.cdist(features, features).topk(k, dim=-1, largest=False).indices


class EdgeConv(nn.Module):
    """One EdgeConv layer of DGCNN: ``max_j MLP([x_i, x_j − x_i])`` over the k neighbours j of i.

    The first layer is linear in ``[x_i, x_j − x_i]``, so it is applied once per point and
    gathered: ``W·[x_i, x_j − x_i] = (W_a − W_b)·x_i + W_b·x_j``.
    """

    def __init__(self, in_features: int, widths: Sequence[int]) -> None:
        super().__init__()
        widths = [int(w) for w in widths]
        self.centre = nn.Linear(in_features, widths[0])
        self.neighbour = nn.Linear(in_features, widths[0], bias=False)
        self.norm = nn.LayerNorm(widths[0])
        self.rest = _mlp(widths)
        self.out_features = widths[-1]

    def forward(self, x: Tensor, idx: Tensor) -> Tensor:
        """``x (B, N, C)``, neighbours ``idx (B, N, k)`` → ``(B, N, out_features)``."""
        neighbour = self.neighbour(x)
        h = (self.centre(x) - neighbour)[:, :, None] + gather_points(neighbour, idx)  # (B, N, k, W)
        h = torch.relu(self.norm(h))
        return self.rest(h).max(dim=2).values


@register("encoder", "dgcnn")
class DGCNNEncoder(nn.Module):
    """DGCNN-style encoder (Wang et al., 2019): EdgeConv layers, then a per-point MLP and max-pool.

    The first EdgeConv groups by 3-D distance (local surface shape: a lens rim, a handle); the
    next ones by distance in feature space (the "dynamic graph"). The outputs of all EdgeConv
    layers are concatenated before the last MLP.

    Args:
        k: Neighbours per point.
        edge_widths: Widths of each EdgeConv layer's MLP.
        widths: Widths of the final per-point MLP; the last is ``feature_dim``.
        input_scale: Centred coordinates are multiplied by this (as ``pointnet``).
    """

    def __init__(self, k: int = 16, edge_widths: Sequence[Sequence[int]] = ((64, 64), (64,)),
                 widths: Sequence[int] = (1024,), input_scale: float = 10.0) -> None:
        super().__init__()
        if k < 1:
            raise ValueError(f"dgcnn k must be >= 1, got {k}")
        self.k = int(k)
        layers, channels = [], 3
        for w in edge_widths:
            layers.append(EdgeConv(channels, w))
            channels = layers[-1].out_features
        self.edges = nn.ModuleList(layers)
        cat = sum(layer.out_features for layer in layers)
        self.head = _mlp([cat, *[int(w) for w in widths]], norm_last=False)
        self.input_scale = float(input_scale)
        self.feature_dim = int(widths[-1])

    def forward(self, points: Tensor) -> Tensor:
        """Global features ``(B, feature_dim)`` of clouds ``(B, N, 3)``."""
        _check_points(points)
        x = (points - points.mean(1, keepdim=True)) * self.input_scale
        k = min(self.k, x.shape[1])
        outs = []
        for layer in self.edges:
            x = layer(x, knn(x, k))
            outs.append(x)
        return self.head(torch.cat(outs, dim=-1)).amax(dim=1)
