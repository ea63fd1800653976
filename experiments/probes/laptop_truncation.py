"""Does cutting a laptop's cloud at an image edge alone cause the sequence's failure?
(experiments/findings/laptop_tracking.md)

Takes the test-split laptops that lie (almost) wholly inside the image (``in_image`` ≥
``--min-in-image``, default 0.9, as ``laptop_views.py`` measures it), back-projects each one's full cloud (mask ∧ depth, as
``rfmpose eval`` crops it), and estimates it with the bundled model (``PoseEstimator``, the
single-frame defaults: K = 50, H = 20, scorer, one refinement pass) once whole and once per
simulated truncation: the points beyond a virtual image edge are dropped, the edge placed on the
right (or bottom) so that a fraction ``keep`` of the cloud's points remains (``keep`` 0.8, 0.6,
0.45: the scene_2 laptop has 50–90 % of its surface in view in 99 of its 120 frames), and
once moved rigidly nearer (``near``: its centroid at 0.42 m along its ray, as close as the
scene_2 laptop; the pixel cut is then taken in the moved cloud's projection). Prints 5°5cm, median errors, and the mean
error rotation axis in the object frame (x = hinge) and the mean translation error in the object
frame, per cut.

Run (CPU, about a minute or two on one thread):

    python experiments/probes/laptop_truncation.py --world data_cache/synth/default [--seed 0] [--ckpt bundled] [--min-in-image 0.9] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from laptop_track import axis_angle  # noqa: E402
from laptop_views import World  # noqa: E402

CUTS = [("whole", None, 1.0), ("right", 0, 0.8), ("right", 0, 0.6), ("right", 0, 0.45),
        ("bottom", 1, 0.8), ("bottom", 1, 0.6), ("near", None, 1.0), ("near+right", 0, 0.6)]
#: "near": the whole cloud moved rigidly along the ray of its centroid to NEAR_M metres (the
#: scene_2 laptop is 0.34–0.50 m away in frames 0–60, the training laptops' median 0.73 m).
NEAR_M = 0.42


def near_shift(p: np.ndarray) -> np.ndarray:
    """The rigid shift that brings a cloud's centroid to NEAR_M metres along its own ray."""
    c = p.mean(0).astype(np.float64)
    return (c / np.linalg.norm(c) * (NEAR_M - np.linalg.norm(c))).astype(np.float32)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", type=Path, default=Path("data_cache/synth/default"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ckpt", default="bundled", help="the model (a checkpoint or a model name)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--min-in-image", type=float, default=0.9)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from rfmpose import PoseEstimator
    from rfmpose.categories import CATEGORIES
    from rfmpose.data.crops import crop_frame
    from rfmpose.metrics.errors import pose_errors

    world = World(args.world)
    K = world.K
    lap = CATEGORIES.index("laptop")
    crops = []
    for meta in sorted((args.world / "test").glob("scene_*/*_meta.txt")):
        prefix = meta.with_name(meta.name[: -len("_meta.txt")])
        for c in crop_frame(prefix, "synth")[0]:
            if int(c["category"]) != lap:
                continue
            R = np.asarray(c["R"], float)
            R = R / np.cbrt(np.linalg.det(R))
            if world.in_image(str(c["model"]), R, np.asarray(c["t"], float), float(c["scale"])) >= args.min_in_image:
                crops.append(c)
    print(f"{len(crops)} test-split laptops with at least {args.min_in_image:.0%} of their surface in view")
    est = PoseEstimator.from_checkpoint(args.ckpt, seed=args.seed)
    result = {}
    print("| cut | keep (points) | n | 5°5cm | rot≤5° | trans≤5cm | median rot | median trans | |E axis| in object frame | mean dt object frame (cm) |")
    print("|:--|--:|--:|--:|--:|--:|--:|--:|:--|:--|")
    for name, dim, keep in CUTS:
        clouds = []
        for c in crops:
            p = np.asarray(c["points"], np.float32)
            if name.startswith("near"):
                p = p + near_shift(p)
            if dim is not None:
                pix = (K["fx"], K["fy"])[dim] * p[:, dim] / p[:, 2] + (K["cx"], K["cy"])[dim]
                p = p[pix <= np.quantile(pix, keep)]
            clouds.append(p)
        poses = est.estimate_batch(clouds, "laptop")
        Rp = np.stack([q["R"] for q in poses]).astype(np.float64)
        tp = np.stack([q["t"] for q in poses]).astype(np.float64)
        Rg = np.stack([np.asarray(c["R"], float) / np.cbrt(np.linalg.det(np.asarray(c["R"], float))) for c in crops])
        tg = np.stack([np.asarray(c["t"], float) + (near_shift(np.asarray(c["points"], np.float32))
                                                     if name.startswith("near") else 0.0) for c in crops])
        rot, tr = pose_errors(Rp, tp, Rg, tg, np.full(len(crops), lap))
        axes = np.array([np.abs(Rg[i].T @ axis_angle(Rp[i] @ Rg[i].T)[1]) for i in range(len(crops)) if rot[i] > 5])
        dts = np.array([Rg[i].T @ (tp[i] - tg[i]) * 100 for i in range(len(crops))])
        s = {"n": len(crops), "5deg5cm": float(np.mean((rot <= 5) & (tr <= 5))), "rot5": float(np.mean(rot <= 5)),
             "trans5": float(np.mean(tr <= 5)), "med_rot": float(np.median(rot)), "med_trans": float(np.median(tr)),
             "axis": axes.mean(0).round(2).tolist() if len(axes) else None, "dt_obj": dts.mean(0).round(2).tolist(),
             "conf": float(np.mean([q.get("confidence", np.nan) for q in poses]))}
        result[f"{name}_{keep}"] = s
        print(f"| {name} | {keep:.2f} | {s['n']} | {100 * s['5deg5cm']:.1f} | {100 * s['rot5']:.1f} | {100 * s['trans5']:.1f} | "
              f"{s['med_rot']:.2f} | {s['med_trans']:.2f} | {s['axis']} | {s['dt_obj']} | conf {s['conf']:.2f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
