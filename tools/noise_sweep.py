"""Accuracy against detector and sensor noise: clean against noisy for each strength, in one run.

Each checkpoint is scored on the test split as ``rfmpose eval`` scores it (the same data module,
estimator, ranker, aggregator and cloud filter of the composed config), once per noise model,
strength and evaluation seed (``seed`` and ``data.seed``: the prior draws, the point sampling
and the noise draws). Rows give the mean over the seeds and, after ±, half the range.

    python tools/noise_sweep.py --ckpt bundled --ckpt RUN/checkpoints/last.ckpt \\
        --strengths 0,0.5,1,1.5 --heldout lowres_mask --seeds 0,1,2 --output noise.md [overrides]

Strength 0 is the exact masks (the crop cache, as plain ``rfmpose eval``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

import numpy as np
import torch

from rfmpose.categories import CATEGORIES
from rfmpose.cli import compose_config
from rfmpose.fileio import write_text
from rfmpose.inference.loading import load_estimator
from rfmpose.machine import describe
from rfmpose.tasks.eval import _dataloader, evaluate

COLUMNS = ("5deg2cm", "5deg5cm", "10deg5cm", "median_rot", "median_trans")
HEADERS = {"5deg2cm": "5°2cm", "5deg5cm": "5°5cm", "10deg5cm": "10°5cm", "median_rot": "median rot (°)",
           "median_trans": "median trans (cm)"}


def score(ckpt: str, noise: str, strength: float, seed: int, overrides: list[str]) -> dict[str, Any]:
    """Accuracies (%) and median errors of one checkpoint under one noise setting and seed:
    the category means, and under each category's name that category's own."""
    cfg = compose_config("eval", [*overrides, f"ckpt={ckpt}", f"seed={seed}", f"data.seed={seed}",
                                  f"data.mask_noise.name={noise}", f"data.mask_noise.strength={strength}"])
    estimator = load_estimator(ckpt, cfg=cfg)
    loader = _dataloader(cfg, "test")
    torch.manual_seed(seed)
    max_batches = cfg.eval.get("max_batches")
    result = evaluate(estimator, loader, max_batches=None if max_batches is None else int(max_batches),
                      compute_map=False)
    metrics = result.metrics
    records = result.records
    out = _scores(metrics["accuracy"]["mean"], records)
    for name, cat in metrics["accuracy"]["per_category"].items():
        if cat.get("count"):
            out[name] = _scores(cat, [r for r in records if r["category"] == name])
    return out


def _scores(accuracy: dict[str, float], records: list[dict]) -> dict[str, float]:
    return {"5deg2cm": 100 * accuracy["5deg2cm"], "5deg5cm": 100 * accuracy["5deg5cm"],
            "10deg5cm": 100 * accuracy["10deg5cm"],
            "median_rot": float(np.median([r["rot_err_deg"] for r in records])),
            "median_trans": float(np.median([r["trans_err_cm"] for r in records]))}


def row(name: str, setting: str, runs: list[dict[str, float]]) -> dict[str, str]:
    """A table row: mean ± half the range over the runs of each column."""
    out = {"model": name, "noise": setting}
    if not runs:
        return {**out, **{key: "-" for key in COLUMNS}}
    for key in COLUMNS:
        values = np.array([r[key] for r in runs])
        spread = (values.max() - values.min()) / 2
        digits = 1 if not key.startswith("median") else 2
        out[key] = f"{values.mean():.{digits}f}" + (f" ± {spread:.{digits}f}" if len(values) > 1 else "")
    return out


def markdown(rows: list[dict[str, str]]) -> str:
    """The rows as a Markdown table."""
    keys = ["model", "noise", *COLUMNS]
    lines = ["| " + " | ".join(HEADERS.get(k, k) for k in keys) + " |",
             "|:--|:--|" + "--:|" * len(COLUMNS)]
    return "\n".join(lines + ["| " + " | ".join(r[k] for k in keys) + " |" for r in rows])


def settings(strengths: list[float], heldout: list[str]) -> list[tuple[str, float, str]]:
    """``(noise model, strength, label)`` of every column setting of the sweep."""
    out = [("detector", s, "clean" if s == 0 else f"detector × {s:g}") for s in strengths]
    return out + [(name, 1.0, f"{name} (held out)") for name in heldout]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", action="append", required=True, help="checkpoint (repeatable)")
    parser.add_argument("--strengths", default="0,0.5,1,1.5", help="detector model strengths (0: clean)")
    parser.add_argument("--heldout", default="lowres_mask", help="held-out noise models at strength 1 ('' for none)")
    parser.add_argument("--seeds", default="0,1,2", help="evaluation seeds")
    parser.add_argument("--per-category", action="store_true", help="also a table per category")
    parser.add_argument("--output", default=None, help="Markdown file to write")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides (data=..., ranker=..., cloud_filter=...)")
    args = parser.parse_args(argv)
    strengths = [float(s) for s in args.strengths.split(",") if s]
    heldout = [h for h in args.heldout.split(",") if h]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    t0, rows, category_rows = time.perf_counter(), [], []
    for ckpt in args.ckpt:
        name = os.path.basename(os.path.dirname(os.path.dirname(ckpt))) if "checkpoints" in ckpt else os.path.basename(ckpt)
        for noise, strength, label in settings(strengths, heldout):
            runs = [score(ckpt, noise, strength, seed, args.overrides) for seed in seeds]
            rows.append(row(name, label, runs))
            print(f"[noise_sweep] {name} {label}: {rows[-1]['5deg5cm']} at 5°5cm", file=sys.stderr, flush=True)
            for category in CATEGORIES:
                category_rows.append(row(f"{name}: {category}", label, [r[category] for r in runs if category in r]))
    table = markdown(rows) + ("\n\nPer category:\n\n" + markdown(category_rows) if args.per_category else "")
    text = (f"{table}\n\nEvaluation seeds {args.seeds} (mean ± half the range). Command: "
            f"`python tools/noise_sweep.py {' '.join(sys.argv[1:] if argv is None else argv)}`. Machine: "
            f"{describe()}, {time.perf_counter() - t0:.0f} s.\n")
    print(text)
    if args.output:
        write_text(args.output, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
