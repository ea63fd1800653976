"""Anatomy of a category's track: per-frame error, handle visibility, frame-to-frame jumps, and
the single-frame estimate of the same frames.

    python experiments/probes/mug_track.py --run RUN --seq SEQ [--category mug] [--single] [--every 2]

``RUN`` is an ``rfmpose track`` run folder of ``SEQ`` (labelled). Prints, for the first instance
of ``--category``: the ground truth's and the estimate's rotation change from frame to frame
(median, 90th percentile, largest), then one line per ``--every``-th frame: the handle's
visibility (mugs), the tracked rotation error and confidence, and with ``--single`` the error
of the bundled model's full single-frame estimate on that frame's cloud (evaluation seed 0).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The rotation angle between two rotation matrices, in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1.0, 1.0))))


def main() -> None:
    import torch

    from rfmpose import PoseEstimator
    from rfmpose.data.sequences import FrameSource
    from rfmpose.metrics.errors import pose_errors

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--seq", required=True)
    ap.add_argument("--category", default="mug")
    ap.add_argument("--single", action="store_true", help="also the single-frame estimate of each frame")
    ap.add_argument("--every", type=int, default=2)
    args = ap.parse_args()
    lines = [json.loads(x) for x in (Path(args.run) / "track.jsonl").read_text().splitlines()]
    key = next(r["instance"] for r in lines if r["category"] == args.category)
    track = {r["frame"]: r for r in lines if r["instance"] == key and "rot_err" in r}
    source = FrameSource(args.seq, num_points=512)
    frames = {i: source[i].samples[key] for i in sorted(track) if key in source[i].samples}
    idx = sorted(frames)
    gt = [angle_deg(frames[a]["R"].numpy(), frames[b]["R"].numpy()) for a, b in zip(idx, idx[1:]) if b == a + 1]
    est = [angle_deg(np.array(track[a]["R"]), np.array(track[b]["R"])) for a, b in zip(idx, idx[1:]) if b == a + 1]
    for name, v in (("ground truth", gt), ("estimate", est)):
        print(f"{key}: {name} rotation change per frame: median {np.median(v):.2f}°, "
              f"90th percentile {np.percentile(v, 90):.2f}°, largest {max(v):.2f}°")
    estimator = PoseEstimator.from_checkpoint(None, seed=0) if args.single else None
    for i in idx[::args.every]:
        s, r = frames[i], track[i]
        text = (f"frame {i:3d}  handle visible {int(bool(s['handle_visible']))}  tracked {r['rot_err']:6.1f}°"
                f"  confidence {r.get('confidence', float('nan')):.2f}")
        if estimator is not None:
            out = estimator.estimate(s["points"].numpy(), args.category)
            rot, _ = pose_errors(torch.tensor(np.asarray(out["R"]), dtype=torch.float32)[None],
                                 torch.tensor(np.asarray(out["t"]), dtype=torch.float32)[None], s["R"][None],
                                 s["t"][None], s["category"][None], s["handle_visible"][None])
            text += f"  single-frame {float(rot[0]):6.1f}°"
        print(text)


if __name__ == "__main__":
    main()
