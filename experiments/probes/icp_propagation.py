"""How far does frame-to-frame registration alone carry a pose? No network: each instance starts
from its perturbed ground truth (the tracking protocol's first frame) and is carried from frame
to frame by ICP of its observed cloud onto the next frame's (:func:`rfmpose.tracking.motion.register`,
what ``track.motion=icp`` carries a track's pose by).

    python experiments/probes/icp_propagation.py SEQ [SEQ ...] [--points 256] [--dist 0.01] [--seed 0]

Prints, per sequence and over all of them, 5°5cm (%) per category and the mean rotation error,
with the tracking protocol's symmetry-aware errors.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np


def main(argv: list[str] | None = None) -> int:
    import torch

    from rfmpose.categories import CATEGORIES
    from rfmpose.data.sequences import FrameSource
    from rfmpose.metrics.errors import pose_errors
    from rfmpose.tracking.motion import register
    from rfmpose.tracking.state import perturb_pose

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seqs", nargs="+")
    ap.add_argument("--points", type=int, default=256, help="points of each cloud ICP reads")
    ap.add_argument("--dist", type=float, default=0.01, help="ICP correspondence distance (m)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    total = defaultdict(list)
    for seq in args.seqs:
        source = FrameSource(seq, num_points=1024)
        gen = torch.Generator().manual_seed(args.seed)
        poses, clouds = {}, {}
        hits = defaultdict(list)
        for frame in source:
            for key, s in frame.samples.items():
                pts = s["points"].numpy().astype(np.float64)
                if key not in poses:
                    R, t = perturb_pose(s["R"][None], s["t"][None], 5.0, 3.0, gen)
                    poses[key] = (R[0].numpy().astype(np.float64), t[0].numpy().astype(np.float64))
                else:
                    R_m, t_m = register(clouds[key], pts, distance=args.dist, points=args.points)
                    R, t = poses[key]
                    poses[key] = (R_m @ R, R_m @ t + t_m)
                    rot, tr = pose_errors(torch.tensor(poses[key][0], dtype=torch.float32)[None],
                                          torch.tensor(poses[key][1], dtype=torch.float32)[None],
                                          s["R"][None].float(), s["t"][None].float(), s["category"].reshape(1),
                                          s["handle_visible"].reshape(1) if "handle_visible" in s else None)
                    cat = CATEGORIES[int(s["category"])]
                    hits[cat].append((float(rot[0]), float(tr[0])))
                clouds[key] = pts
        for cat, v in hits.items():
            total[cat] += v
        print(seq, _table(hits))
    print("all", _table(total))
    return 0


def _table(hits: dict) -> str:
    parts = []
    for cat in sorted(hits):
        v = np.array(hits[cat])
        parts.append(f"{cat} {100 * np.mean((v[:, 0] <= 5) & (v[:, 1] <= 5)):.1f} ({np.mean(v[:, 0]):.1f}°)")
    mean = np.mean([np.mean((np.array(v)[:, 0] <= 5) & (np.array(v)[:, 1] <= 5)) for v in hits.values()])
    return f"5°5cm {100 * mean:.1f}: " + ", ".join(parts)


if __name__ == "__main__":
    raise SystemExit(main())
