"""Cloud filters (registry kind ``cloud_filter``): what runs on an object's points before the
encoder, so that a minority of points that are not the object (mask bleed onto the wall behind,
flying pixels, a false-positive fragment) cannot drag the estimate.

A filter maps clouds ``(B, N, 3)`` to clouds of the same shape and the fraction of points it
kept ``(B,)``; dropped points are replaced by repeating the kept ones in order, so a cloud
whose points are all kept comes back unchanged.

* ``none``: keeps every point.
* ``trim``: drops the points farther from the cloud's median than ``factor`` × the
  ``quantile``-th distance to it plus ``margin_m`` (1.5 × the 80th percentile + 3 cm): the
  wall a bleeding mask reaches metres behind the object, far flying pixels. Points on a
  surface touching the object (the table under it) stay; models trained with the detector
  model learn to ignore them (``docs/data.md``, "Detector and sensor noise").
"""

from __future__ import annotations

import torch
from torch import Tensor

from rfmpose.registry import register


def repeat_kept(points: Tensor, keep: Tensor) -> Tensor:
    """Clouds ``(B, N, 3)`` whose dropped points (``keep`` False) are replaced by the kept ones,
    repeated in order; a row with no kept point is returned as it is."""
    b, n, _ = points.shape
    keep = keep | ~keep.any(1, keepdim=True)
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)
    count = keep.sum(1, keepdim=True)
    idx = order.gather(1, torch.arange(n, device=points.device)[None, :] % count)
    return points.gather(1, idx[..., None].expand(-1, -1, 3))


@register("cloud_filter", "none")
class KeepAll:
    """Keeps every point."""

    def __call__(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """``(points, ones (B,))``."""
        return points, torch.ones(points.shape[0], dtype=points.dtype, device=points.device)


@register("cloud_filter", "trim")
class RadialTrim:
    """Drops the points far from the cloud's median: farther than ``factor`` × the
    ``quantile``-th distance to it plus ``margin_m``.

    Args:
        quantile: Quantile of the distances to the median that sets the object's reach.
        factor: Multiple of that reach kept.
        margin_m: Added to the reach (metres).
    """

    def __init__(self, quantile: float = 0.8, factor: float = 1.5, margin_m: float = 0.03) -> None:
        from rfmpose.errors import UserError

        if not (0.0 < float(quantile) <= 1.0 and float(factor) > 0 and float(margin_m) >= 0):
            raise UserError(f"cloud_filter trim: quantile={quantile}, factor={factor}, margin_m={margin_m}; "
                            "expected 0 < quantile <= 1, factor > 0 and margin_m >= 0")
        self.quantile, self.factor, self.margin_m = float(quantile), float(factor), float(margin_m)

    @torch.no_grad()
    def __call__(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """``(filtered (B, N, 3), kept fraction (B,))``."""
        d = (points - points.median(dim=1).values[:, None, :]).norm(dim=-1)
        reach = self.factor * torch.quantile(d, self.quantile, dim=1) + self.margin_m
        keep = d <= reach[:, None]
        return repeat_kept(points, keep), keep.to(points.dtype).mean(1)
