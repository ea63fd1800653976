"""Per-frame anatomy of one instance's track in an ``rfmpose track`` run (made for the laptop of
``data_cache/synth/default/seq/scene_2``; experiments/findings/laptop_tracking.md).

For every line of the instance in ``track.jsonl``: the state, confidence, rotation / translation
error, the error rotation ``E = R_pred R_gtᵀ`` as an angle and an axis *in the object frame*
(``R_gtᵀ · axis``: x = hinge, y = keyboard normal, z = front–back for a laptop), the
translation error split into the camera's depth (z) and image-plane parts and into the object
frame, the predicted / true box size, and view facts of the frame: mask pixels, valid points,
whether the mask touches the image border (a truncated view), and the angle between the line
of sight and the object's y axis (90° = the base seen edge-on).

Run (after ``rfmpose track ... run_dir=RUN``):

    python experiments/probes/laptop_track.py RUN [RUN2 ...] --seq data_cache/synth/default/seq/scene_2 \
        --instance laptop_test_003 [--every 5] [--json OUT.json]

Prints a per-frame table of the first run (every ``--every``-th frame) and per-run summaries
(5°5cm over scored lines, by frame window, the fraction of failures that are rotation-only,
translation-only or both). Reads only the run folders and the sequence; CPU, seconds.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def axis_angle(E: np.ndarray) -> tuple[float, np.ndarray]:
    """Angle (°) and unit axis of a rotation matrix."""
    c = max(-1.0, min(1.0, (np.trace(E) - 1) / 2))
    ang = math.acos(c)
    if ang < 1e-6:
        return 0.0, np.array([1.0, 0.0, 0.0])
    if math.pi - ang < 1e-3:  # near 180°: from the symmetric part
        M = (E + np.eye(3)) / 2
        ax = M[np.argmax(np.diag(M))]
        return math.degrees(ang), ax / np.linalg.norm(ax)
    ax = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]) / (2 * math.sin(ang))
    return math.degrees(ang), ax


def frame_facts(seq: Path, instance: str) -> dict[int, dict]:
    """Ground truth and view facts per frame index, from the label / mask / depth files."""
    import pickle

    from PIL import Image

    facts = {}
    prefixes = sorted(p.with_name(p.name[: -len("_meta.txt")]) for p in seq.glob("*_meta.txt"))
    for idx, prefix in enumerate(prefixes):
        label = pickle.load(open(f"{prefix}_label.pkl", "rb"))
        if instance not in label["model_list"]:
            continue
        j = label["model_list"].index(instance)
        inst_id = label["instance_ids"][j]
        mask = np.array(Image.open(f"{prefix}_mask.png"))
        depth = np.array(Image.open(f"{prefix}_depth.png"))
        m = mask == inst_id
        ys, xs = np.nonzero(m)
        H, W = mask.shape
        border = bool(m.size and len(xs) and (xs.min() == 0 or ys.min() == 0 or xs.max() == W - 1 or ys.max() == H - 1))
        R = np.asarray(label["rotations"][j], dtype=float)
        s = np.cbrt(np.linalg.det(R))
        R = R / s
        t = np.asarray(label["translations"][j], dtype=float)
        view = -t / np.linalg.norm(t)                      # object -> camera direction
        y_cam = R[:, 1]
        facts[idx] = {"R": R, "t": t, "pixels": int(m.sum()), "points": int((m & (depth > 0)).sum()),
                      "border": border, "view_y_deg": math.degrees(math.acos(np.clip(view @ y_cam, -1, 1))),
                      "size": np.asarray(label["size"][j], dtype=float) * float(label["scales"][j]),
                      "depth_m": float(t[2])}
    return facts


def analyse(run: Path, facts: dict[int, dict], instance: str) -> list[dict]:
    rows = []
    for line in open(run / "track.jsonl"):
        rec = json.loads(line)
        if rec["instance"] != instance or rec["frame"] not in facts:
            continue
        f = facts[rec["frame"]]
        Rp, tp = np.asarray(rec["R"]), np.asarray(rec["t"])
        ang, ax = axis_angle(Rp @ f["R"].T)
        ax_obj = f["R"].T @ ax
        dt = (tp - f["t"]) * 100
        dt_obj = f["R"].T @ dt
        rows.append({"frame": rec["frame"], "state": rec["state"], "scored": rec["scored"],
                     "conf": rec.get("confidence"), "rot": rec.get("rot_err"), "trans": rec.get("trans_err"),
                     "E_deg": ang, "E_axis_obj": ax_obj.round(2).tolist(), "dt_cam_cm": dt.round(2).tolist(),
                     "dt_obj_cm": dt_obj.round(2).tolist(), "size_pred": rec.get("size"),
                     **{k: f[k] for k in ("pixels", "points", "border", "view_y_deg", "depth_m")}})
    return rows


def ok(r: dict) -> bool:
    return r["rot"] is not None and r["rot"] <= 5 and r["trans"] <= 5


def summary(rows: list[dict]) -> dict:
    sc = [r for r in rows if r["scored"] and r["rot"] is not None]
    out = {"n": len(sc), "5deg5cm": float(np.mean([ok(r) for r in sc])) if sc else None,
           "rot_le5": float(np.mean([r["rot"] <= 5 for r in sc])), "trans_le5": float(np.mean([r["trans"] <= 5 for r in sc])),
           "trans_le2": float(np.mean([r["trans"] <= 2 for r in sc])),
           "median_rot": float(np.median([r["rot"] for r in sc])), "median_trans": float(np.median([r["trans"] for r in sc])),
           "max_rot": float(max(r["rot"] for r in sc))}
    fails = [r for r in sc if not ok(r)]
    out["fail_rot_only"] = sum(r["rot"] > 5 and r["trans"] <= 5 for r in fails)
    out["fail_trans_only"] = sum(r["rot"] <= 5 and r["trans"] > 5 for r in fails)
    out["fail_both"] = sum(r["rot"] > 5 and r["trans"] > 5 for r in fails)
    windows = {}
    for lo in range(0, 120, 20):
        w = [r for r in sc if lo <= r["frame"] < lo + 20]
        if w:
            windows[f"{lo}-{lo + 19}"] = {"5deg5cm": round(float(np.mean([ok(r) for r in w])), 3),
                                          "rot": round(float(np.mean([r["rot"] for r in w])), 2),
                                          "trans": round(float(np.mean([r["trans"] for r in w])), 2),
                                          "view_y": round(float(np.mean([r["view_y_deg"] for r in w])), 1),
                                          "depth_m": round(float(np.mean([r["depth_m"] for r in w])), 3),
                                          "border": round(float(np.mean([r["border"] for r in w])), 2)}
    out["windows"] = windows
    dts = np.array([r["dt_obj_cm"] for r in sc])
    out["mean_dt_obj_cm"] = dts.mean(0).round(2).tolist()
    out["mean_dt_cam_cm"] = np.array([r["dt_cam_cm"] for r in sc]).mean(0).round(2).tolist()
    axes = np.array([np.abs(r["E_axis_obj"]) for r in sc if r["rot"] > 5])
    out["mean_abs_err_axis_obj_failing"] = axes.mean(0).round(2).tolist() if len(axes) else None
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--seq", type=Path, default=Path("data_cache/synth/default/seq/scene_2"))
    ap.add_argument("--instance", default="laptop_test_003")
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    facts = frame_facts(args.seq, args.instance)
    result = {}
    for k, run in enumerate(args.runs):
        rows = analyse(run, facts, args.instance)
        if k == 0:
            print(f"{run}: {args.instance}")
            print(" fr state         conf   rot°  tr_cm   E°  E-axis(obj)          dt_obj_cm             pix  pts  border view∠y depth")
            for r in rows[:: args.every]:
                conf = "  -  " if r["conf"] is None else f"{r['conf']:.2f}"
                print(f"{r['frame']:3d} {r['state']:13s} {conf:>5s} {r['rot']:6.2f} {r['trans']:6.2f} {r['E_deg']:5.1f} "
                      f"{str(r['E_axis_obj']):20s} {str(r['dt_obj_cm']):22s} {r['pixels']:6d} {r['points']:5d} "
                      f"{int(r['border']):3d} {r['view_y_deg']:6.1f} {r['depth_m']:.3f}")
        s = summary(rows)
        result[str(run)] = {"summary": s, "rows": rows}
        print(f"\n{run}: {json.dumps({k: v for k, v in s.items() if k != 'windows'})}")
        for w, v in s["windows"].items():
            print(f"   frames {w}: {v}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
