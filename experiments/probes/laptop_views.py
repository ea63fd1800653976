"""How much of each laptop lies inside the image, and how single-frame accuracy depends on it
(experiments/findings/laptop_tracking.md).

For every laptop line of a ``predictions.jsonl`` (``rfmpose eval ... run_dir=RUN``) or a
``track.jsonl`` (``rfmpose track ... run_dir=RUN``, best with ``track.init=detect
track.reinit_confidence=1.0`` so that every frame is a fresh single-frame estimate), it reads the
ground truth of the frame (``_label.pkl``), samples the object's mesh surface
(``<world>/obj_models/<model>.npz``, metres, area-weighted, 4,000 points), poses it (``R·v + t``) and
projects it with the world's intrinsics (``world.json``): ``in_image`` is the fraction of the
surface that falls inside the 640×480 frame (1.0: the whole laptop is in view; truncation by the
image border lowers it; occlusion is not counted). ``border`` says whether the crop's mask box
touches the image edge. Accuracy (5°5cm, rot ≤ 5°, trans ≤ 5 cm, trans ≤ 2 cm) is then binned by
``in_image``.

Run:

    python experiments/probes/laptop_views.py --world data_cache/synth/default \
        --eval outputs/probe_trk/eval_test_s0/predictions.jsonl \
        --track outputs/probe_trk/detall_s0/track.jsonl --seq data_cache/synth/default/seq/scene_2 \
        [--json OUT.json]

CPU, seconds. Either input may be left out.
"""

from __future__ import annotations

import argparse
import json
import pickle
from pathlib import Path

import numpy as np

BINS = [(0.0, 0.5), (0.5, 0.7), (0.7, 0.9), (0.9, 0.999), (0.999, 1.01)]


def surface_points(npz: Path, n: int = 4000, seed: int = 0) -> np.ndarray:
    z = np.load(npz)
    v, f = z["vertices"].astype(float), z["triangles"]
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(f), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[idx] + (s * (1 - r2))[:, None] * b[idx] + (s * r2)[:, None] * c[idx]


class World:
    def __init__(self, root: Path) -> None:
        self.root = root
        intr = json.loads((root / "world.json").read_text())["intrinsics"]
        self.K = intr
        self._pts: dict[str, np.ndarray] = {}

    def points(self, model: str) -> np.ndarray:
        if model not in self._pts:
            self._pts[model] = surface_points(self.root / "obj_models" / f"{model}.npz")
        return self._pts[model]

    def in_image(self, model: str, R: np.ndarray, t: np.ndarray, scale: float) -> float:
        # obj_models vertices are in metres in the object frame (rfmpose.data.synth), so
        # ``scale`` (the NOCS diagonal) is not applied again
        p = (R @ self.points(model).T).T + t
        k = self.K
        z = p[:, 2]
        u = k["fx"] * p[:, 0] / z + k["cx"]
        v = k["fy"] * p[:, 1] / z + k["cy"]
        inside = (z > 0) & (u >= 0) & (u < k["width"]) & (v >= 0) & (v < k["height"])
        return float(inside.mean())


def label_of(prefix: Path, instance_id: int) -> tuple[str, np.ndarray, np.ndarray, float]:
    lab = pickle.load(open(f"{prefix}_label.pkl", "rb"))
    j = list(lab["instance_ids"]).index(instance_id)
    R = np.asarray(lab["rotations"][j], dtype=float)
    R = R / np.cbrt(np.linalg.det(R))
    return lab["model_list"][j], R, np.asarray(lab["translations"][j], dtype=float), float(lab["scales"][j])


def table(rows: list[dict], title: str) -> dict:
    print(f"\n{title}: {len(rows)} laptops")
    print("| in image | n | 5°5cm | rot≤5° | trans≤5cm | trans≤2cm | median rot | median trans | mean depth |")
    print("|:--|--:|--:|--:|--:|--:|--:|--:|--:|")
    out = {}
    for lo, hi in BINS + [(0.0, 1.01)]:
        b = [r for r in rows if lo <= r["in_image"] < hi]
        if not b:
            continue
        s = {"n": len(b), "5deg5cm": np.mean([r["rot"] <= 5 and r["trans"] <= 5 for r in b]),
             "rot5": np.mean([r["rot"] <= 5 for r in b]), "trans5": np.mean([r["trans"] <= 5 for r in b]),
             "trans2": np.mean([r["trans"] <= 2 for r in b]), "med_rot": np.median([r["rot"] for r in b]),
             "med_trans": np.median([r["trans"] for r in b]), "depth": np.mean([r["depth"] for r in b])}
        name = "all" if (lo, hi) == (0.0, 1.01) else f"{lo:.2f}–{min(hi, 1):.2f}"
        out[name] = {k: float(v) for k, v in s.items()}
        print(f"| {name} | {s['n']} | {100 * s['5deg5cm']:.1f} | {100 * s['rot5']:.1f} | {100 * s['trans5']:.1f} | "
              f"{100 * s['trans2']:.1f} | {s['med_rot']:.2f} | {s['med_trans']:.2f} | {s['depth']:.3f} |")
    bd = [r for r in rows if r["border"]]
    print(f"mask touches the image border: {len(bd)}/{len(rows)}; 5°5cm there "
          f"{100 * np.mean([r['rot'] <= 5 and r['trans'] <= 5 for r in bd]) if bd else float('nan'):.1f} %")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--world", type=Path, default=Path("data_cache/synth/default"))
    ap.add_argument("--eval", type=Path, nargs="*", default=[])
    ap.add_argument("--track", type=Path, nargs="*", default=[])
    ap.add_argument("--seq", type=Path, default=Path("data_cache/synth/default/seq/scene_2"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    world = World(args.world)
    W, H = world.K["width"], world.K["height"]
    result = {}
    for path in args.eval:
        rows = []
        for line in open(path):
            r = json.loads(line)
            if r["category"] != "laptop":
                continue
            _, scene, frame = r["frame_id"].split("/")[-3:]
            prefix = args.world / "test" / scene / frame
            model, R, t, s = label_of(prefix, int(r["instance_id"]))
            y1, x1, y2, x2 = r.get("bbox") or [1, 1, H - 1, W - 1]
            rows.append({"frame_id": r["frame_id"], "model": model, "rot": r["rot_err_deg"], "trans": r["trans_err_cm"],
                         "in_image": world.in_image(model, R, t, s), "depth": float(t[2]),
                         "border": bool(y1 <= 0 or x1 <= 0 or y2 >= H or x2 >= W)})
        result[str(path)] = {"bins": table(rows, f"{path} (single frames, test split)"), "rows": rows}
    for path in args.track:
        rows = []
        prefixes = sorted(p.with_name(p.name[: -len("_meta.txt")]) for p in args.seq.glob("*_meta.txt"))
        for line in open(path):
            r = json.loads(line)
            if r["category"] != "laptop" or not r["scored"]:
                continue
            prefix = prefixes[r["frame"]]
            model, R, t, s = label_of(prefix, int(r["instance_id"]))
            from PIL import Image

            m = np.array(Image.open(f"{prefix}_mask.png")) == int(r["instance_id"])
            ys, xs = np.nonzero(m)
            rows.append({"frame": r["frame"], "model": model, "rot": r["rot_err"], "trans": r["trans_err"],
                         "in_image": world.in_image(model, R, t, s), "depth": float(t[2]),
                         "border": bool(xs.min() == 0 or ys.min() == 0 or xs.max() == W - 1 or ys.max() == H - 1)})
        result[str(path)] = {"bins": table(rows, f"{path} (sequence)"), "rows": rows}
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
