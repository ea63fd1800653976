"""The table of experiments/probes/laptop_settings.sh: per tracker setting and seed, the laptop's
and the mean 5°5cm (%) from summary.json, the laptop's mean errors and how many of its lines were
(re-)detections (from track.jsonl).

Run (after the .sh):  python experiments/probes/laptop_settings_table.py [--root outputs/probe_trk]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

NAMES = ["default", "detect_init", "detect_every", "reinit03", "reinit05", "k30", "t05", "t085", "t095"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=Path("outputs/probe_trk"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    args = ap.parse_args(argv)
    print("| setting | seed | laptop 5°5cm | laptop rot (°) | laptop trans (cm) | laptop detections | laptop mean conf | mean 5°5cm | bowl | camera | mug | net s |")
    print("|:--|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|")
    for name in NAMES:
        for s in args.seeds:
            run = args.root / f"{name}_s{s}"
            if not (run / "summary.json").exists():
                continue
            sm = json.loads((run / "summary.json").read_text())
            m = sm["metrics"]
            pc = m["per_category"]
            lines = [json.loads(x) for x in open(run / "track.jsonl")]
            lap = [x for x in lines if x["category"] == "laptop" and x["status"] != "lost"]
            det = sum(x["status"] == "init" and x["init"] == "detect" for x in lap)
            confs = [x["confidence"] for x in lap if x.get("confidence") is not None]
            conf = f"{sum(confs) / len(confs):.2f}" if confs else "-"
            print(f"| {name} | {s} | {100 * pc['laptop']['5deg5cm']:.1f} | {pc['laptop']['rot_err']:.2f} | "
                  f"{pc['laptop']['trans_err']:.2f} | {det} | {conf} | {100 * m['mean']['5deg5cm']:.1f} | "
                  f"{100 * pc['bowl']['5deg5cm']:.1f} | {100 * pc['camera']['5deg5cm']:.1f} | {100 * pc['mug']['5deg5cm']:.1f} | "
                  f"{sm['timing']['network_s']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
