"""Which cloud filter in front of the encoder (``findings/robustness.md``).

Scores a checkpoint on the default world's test split, clean or under the detector model,
with each candidate filter applied to the sampled clouds: the product's ``none`` and ``trim``
and a connected-components filter that did not make it into the product (below).

    python experiments/probes/cloud_filters.py [--ckpt CKPT] [--strength 1.0] [--noise detector]

Prints, per filter: 5°2cm, 5°5cm, 10°5cm, median errors, the share of points kept and the
filter's time per object.
"""

from __future__ import annotations

import argparse
import time

import torch

from rfmpose import PoseEstimator, registry
from rfmpose.data.datamodules import SynthDataModule
from rfmpose.inference.filters import repeat_kept
from rfmpose.metrics.errors import pose_errors


class ConnectedCore:
    """Keeps the points linked to the cloud's core: each point links to its ``neighbours``
    nearest points closer than ``radius_factor`` × the cloud's typical spacing (at least
    ``min_radius_m``); the component grown from the dense point nearest the median is kept."""

    def __init__(self, neighbours: int = 8, radius_factor: float = 3.0, min_radius_m: float = 0.01,
                 max_hops: int = 256) -> None:
        self.neighbours, self.radius_factor = neighbours, radius_factor
        self.min_radius_m, self.max_hops = min_radius_m, max_hops

    @torch.no_grad()
    def __call__(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, _ = points.shape
        k = min(self.neighbours, n - 1)
        dist, nbr = torch.cdist(points, points).topk(k + 1, dim=-1, largest=False)
        dist, nbr = dist[..., 1:], nbr[..., 1:]
        spacing = dist[..., -1].median(dim=1).values
        link = dist <= torch.clamp(self.radius_factor * spacing, min=self.min_radius_m)[:, None, None]
        from_median = (points - points.median(dim=1).values[:, None, :]).norm(dim=-1)
        dense = dist[..., -1] <= spacing[:, None]
        seed = torch.where(dense, from_median, torch.full_like(from_median, float("inf"))).argmin(1)
        reached = torch.zeros(b, n, dtype=torch.bool)
        reached[torch.arange(b), seed] = True
        flat, zeros = nbr.reshape(b, -1), torch.zeros(b, n, dtype=points.dtype)
        for _ in range(self.max_hops):
            pulled = (reached.gather(1, flat).view(b, n, k) & link).any(-1)
            pushed = zeros.scatter_reduce(1, flat, (reached[..., None] & link).reshape(b, -1).to(points.dtype),
                                          reduce="amax") > 0
            grown = reached | pulled | pushed
            if torch.equal(grown, reached):
                break
            reached = grown
        return repeat_kept(points, reached), reached.to(points.dtype).mean(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", default=None, help="checkpoint (default: the bundled model)")
    parser.add_argument("--strength", type=float, default=1.0)
    parser.add_argument("--noise", default="detector")
    args = parser.parse_args()
    torch.manual_seed(0)
    est = PoseEstimator.from_checkpoint(args.ckpt, {"cloud_filter": "none"})
    dm = SynthDataModule(mask_noise={"name": args.noise, "strength": args.strength})
    dm.setup("test")
    filters = {"none": registry.build("cloud_filter", "none"), "trim": registry.build("cloud_filter", "trim"),
               "connected": ConnectedCore()}
    for name, flt in filters.items():
        rot, trans, kept, seconds = [], [], [], 0.0
        for batch in dm.test_dataloader():
            start = time.perf_counter()
            points, frac = flt(batch["points"])
            seconds += time.perf_counter() - start
            out = est.estimate_samples({**batch, "points": points}, generator=torch.Generator().manual_seed(0))
            r, t = pose_errors(out["R"].double(), out["t"].double(), batch["R"].double(), batch["t"].double(),
                               batch["category"], batch["handle_visible"])
            rot.append(r), trans.append(t), kept.append(frac)
        r, t, kept = torch.cat(rot), torch.cat(trans), torch.cat(kept)

        def acc(deg: float, cm: float) -> float:
            return float(((r <= deg) & (t <= cm)).double().mean() * 100)

        print(f"{name:9s} {args.noise} x {args.strength:g}: 5°2cm {acc(5, 2):.1f}  5°5cm {acc(5, 5):.1f}  "
              f"10°5cm {acc(10, 5):.1f}  median {r.median():.2f}° {t.median():.2f} cm  kept {kept.mean():.3f} "
              f"(under 0.99: {(kept < 0.99).double().mean():.3f})  {seconds / len(r) * 1e3:.2f} ms/object")


if __name__ == "__main__":
    main()
