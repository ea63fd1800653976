"""Training augmentation of object samples, after FS-Net and GenPose.

Three steps, each optional, applied to a sample dict of the contract (torch tensors) so that
the labels stay consistent with the augmented points:

1. rotation perturbation: the cloud is rotated by a random ``ΔR`` (angle up to
   ``rot_deg`` about a uniformly random axis) about the object origin ``t``:
   ``p' = ΔR (p − t) + t``, ``R' = ΔR R``, ``t' = t``;
2. per-axis box scaling in the object frame: ``p' = R S Rᵀ (p − t) + t`` with
   ``S = diag(s_x, s_y, s_z)``, ``s ~ U(scale_range)`` per axis (``s_x = s_z`` for the
   y-symmetric categories, to keep them symmetric), ``size' = S size``, ``scale' = ‖size'‖``
   (NOCS sizes have a unit diagonal);
3. point jitter: i.i.d. Gaussian noise of ``jitter_std`` clipped at ``jitter_clip`` (metres),
   and optionally a global shift ``N(0, shift_std)`` applied to both points and ``t``;
4. image-border truncation (off by default): with probability ``truncate_prob`` the cloud is cut
   as an image edge cuts an object that leaves the frame: one of the four edges at random, at the
   plane through the camera centre that keeps a fraction ``keep ~ U(truncate_keep)`` of the
   points (those with the smallest ``±x/z`` or ``±y/z``), then resampled to its point count. The
   labels stay: the object is the same, less of it is seen.

Evaluation never augments (the data modules pass no augmenter to val/test sets).
"""

from __future__ import annotations

import math
from typing import Any

import torch

from rfmpose.categories import CATEGORIES, SYMMETRIC_CATEGORIES

_SYM_IDX = torch.tensor([CATEGORIES.index(c) for c in SYMMETRIC_CATEGORIES])


def _axis_angle(axis: torch.Tensor, angle: float) -> torch.Tensor:
    axis = axis / axis.norm()
    k = torch.zeros(3, 3, dtype=axis.dtype)
    k[0, 1], k[0, 2], k[1, 2] = -axis[2], axis[1], -axis[0]
    k = k - k.T
    return torch.eye(3, dtype=axis.dtype) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


class Augment:
    """Callable augmenter of one object sample.

    Args:
        enabled: Master switch.
        rot_deg: Maximum rotation perturbation (degrees); 0 disables it.
        scale_range: ``(lo, hi)`` per-axis scale factors; ``(1, 1)`` disables it.
        jitter_std: Per-point Gaussian noise (metres); 0 disables it.
        jitter_clip: Noise clip (metres).
        shift_std: Global translation noise (metres), applied to points and ``t``.
        prob: Probability of applying each of steps 1–3.
        truncate_prob: Probability of the image-border cut (step 4); 0 disables it.
        truncate_keep: ``(lo, hi)`` range of the fraction of points the cut keeps.
        generator: Optional torch generator (tests).
    """

    def __init__(self, enabled: bool = True, rot_deg: float = 15.0,
                 scale_range: tuple[float, float] = (0.8, 1.2), jitter_std: float = 0.002,
                 jitter_clip: float = 0.005, shift_std: float = 0.0, prob: float = 1.0,
                 truncate_prob: float = 0.0, truncate_keep: tuple[float, float] = (0.4, 0.9),
                 generator: torch.Generator | None = None) -> None:
        self.enabled, self.rot_deg = bool(enabled), float(rot_deg)
        self.scale_range = (float(scale_range[0]), float(scale_range[1]))
        self.jitter_std, self.jitter_clip = float(jitter_std), float(jitter_clip)
        self.shift_std, self.prob, self.g = float(shift_std), float(prob), generator
        self.truncate_prob = float(truncate_prob)
        self.truncate_keep = (float(truncate_keep[0]), float(truncate_keep[1]))
        if not 0.0 < self.truncate_keep[0] <= self.truncate_keep[1] <= 1.0:
            raise ValueError(f"truncate_keep={truncate_keep!r}; expected 0 < lo <= hi <= 1")

    def _u(self, *shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=self.g)

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        if not self.enabled:
            return sample
        s = dict(sample)
        p, R, t, size = s["points"], s["R"], s["t"], s["size"]
        if self.rot_deg > 0 and self._u(1).item() < self.prob:
            axis = torch.randn(3, generator=self.g, dtype=torch.float64)
            dR = _axis_angle(axis, math.radians(self.rot_deg) * self._u(1).item()).to(p.dtype)
            p = (p - t) @ dR.T + t
            R = dR @ R
        lo, hi = self.scale_range
        if (lo, hi) != (1.0, 1.0) and self._u(1).item() < self.prob:
            f = lo + (hi - lo) * self._u(3).to(p.dtype)
            if int(s["category"]) in _SYM_IDX.tolist():
                f[2] = f[0]
            p = ((p - t) @ R) * f @ R.T + t
            size = size * f
            s["scale"] = size.norm().to(s["scale"].dtype)
        if self.jitter_std > 0 and self._u(1).item() < self.prob:
            noise = torch.randn(p.shape, generator=self.g, dtype=p.dtype) * self.jitter_std
            p = p + noise.clamp(-self.jitter_clip, self.jitter_clip)
        if self.shift_std > 0 and self._u(1).item() < self.prob:
            d = torch.randn(3, generator=self.g, dtype=p.dtype) * self.shift_std
            p, t = p + d, t + d
        if self.truncate_prob > 0 and self._u(1).item() < self.truncate_prob:
            p = self.truncate(p)
        s["points"], s["R"], s["t"], s["size"] = p.contiguous(), R, t, size
        return s

    def truncate(self, p: torch.Tensor) -> torch.Tensor:
        """Step 4 on points ``(N, 3)`` in the camera frame: the image-border cut, resampled to N."""
        lo, hi = self.truncate_keep
        keep = lo + (hi - lo) * self._u(1).item()
        edge = int(self._u(1).item() * 4) % 4  # right, left, bottom, top
        coord = p[:, 0 if edge < 2 else 1] / p[:, 2].clamp_min(1e-6)
        coord = coord if edge % 2 == 0 else -coord
        kept = p[coord <= torch.quantile(coord, keep)]
        pick = torch.randint(0, len(kept), (len(p),), generator=self.g)
        return kept[pick]


def build_augment(cfg: dict[str, Any] | None) -> Augment | None:
    """An :class:`Augment` from a config mapping (None or ``enabled: false`` → None)."""
    if not cfg:
        return None
    cfg = dict(cfg)
    if not cfg.get("enabled", True):
        return None
    known = {"enabled", "rot_deg", "scale_range", "jitter_std", "jitter_clip", "shift_std", "prob",
             "truncate_prob", "truncate_keep"}
    unknown = set(cfg) - known
    if unknown:
        from rfmpose.errors import UserError

        raise UserError(f"unknown data.augment option(s) {', '.join(sorted(unknown))}; "
                        f"expected: {', '.join(sorted(known))}")
    try:
        return Augment(**cfg)
    except ValueError as exc:
        from rfmpose.errors import UserError

        raise UserError(f"data.augment: {exc}") from None
