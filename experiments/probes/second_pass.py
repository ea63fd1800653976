"""Does a second, warm-started pass of the flow sharpen a single-frame estimate (``findings/second_pass.md``)?

Tracking seeds each frame's flow with the previous frame's estimate (``x_t0 = t0·x + (1 − t0)·ε``,
K = 10, H' = 6) and is more accurate than single-frame estimation (docs/results.md, Tracking).
This probe seeds the same warm start with the single-frame estimate of the same cloud: a
test-time refinement by the model's own flow and ranker. It led to ``sampling.refine`` (one
pass, start 0.9, 2 steps, K = 50), which this probe measured before it existed. Validation world (not the test split),
clean and under the detector model, evaluation seeds 0 and 1.

    python experiments/probes/second_pass.py [--ckpt CKPT] [--root data_cache/synth/val_seed1]
"""

from __future__ import annotations

import argparse

import torch

from rfmpose.categories import CATEGORIES
from rfmpose.cli import compose_config
from rfmpose.inference.checkpoints import load_pose_model
from rfmpose.metrics.errors import pose_errors
from rfmpose.registry import build

PASSES = {"single frame": None, "+ K 50, t0 0.7, H 6": (50, 0.7, 6), "+ K 50, t0 0.8, H 4": (50, 0.8, 4),
          "+ K 50, t0 0.9, H 2": (50, 0.9, 2), "+ K 25, t0 0.8, H 4": (25, 0.8, 4)}


@torch.no_grad()
def run(model, root: str, strength: float, seed: int) -> dict[str, list]:
    cfg = compose_config("eval", [f"data.root={root}", f"data.mask_noise.strength={strength}"])
    dm = build("datamodule", cfg.data)
    dm.setup("test")
    rows: dict[str, list] = {}
    for i, batch in enumerate(dm.test_dataloader()):
        points = model.observe(batch["points"])[0]
        b = {**batch, "points": points}
        g = torch.Generator().manual_seed(1000 * seed + i)
        first = model.estimate(b, {"cloud_filter": "none", "refine": 0}, generator=g)  # the single pass
        for name, spec in PASSES.items():
            out = first
            if spec is not None:
                k, t0, h = spec
                x = model.encode_pose(first["R"], first["t"], points)
                out = model.estimate(b, {"num_candidates": k, "steps": h, "cloud_filter": "none", "refine": 0}, x_init=x, t0=t0, generator=g)
            rows.setdefault(name, []).append((*pose_errors(out["R"].double(), out["t"].double(), batch["R"].double(),
                                                           batch["t"].double(), batch["category"],
                                                           batch["handle_visible"]), batch["category"]))
    return rows


def table(rows: dict[str, list]) -> dict[str, list[float]]:
    out = {}
    for name, r in rows.items():
        rot, trans, cat = (torch.cat([x[j] for x in r]) for j in range(3))
        ok = ((rot <= 5) & (trans <= 2)).double()
        cells = [100 * ok[cat == c].mean().item() for c in range(len(CATEGORIES)) if (cat == c).any()]
        out[name] = cells + [sum(cells) / len(cells)]
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", default="rfmpose/assets/default_model.ckpt")
    parser.add_argument("--root", default="data_cache/synth/val_seed1")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--strengths", default="0,1")
    args = parser.parse_args(argv)
    model, _ = load_pose_model(args.ckpt)
    model.eval()
    results = {}
    for strength in (float(s) for s in args.strengths.split(",")):
        for seed in (int(s) for s in args.seeds.split(",")):
            t = table(run(model, args.root, strength, seed))
            results[(strength, seed)] = t
            print(f"\ndetector strength {strength:g}, seed {seed}: 5°2cm\npipeline | " + " | ".join(CATEGORIES)
                  + " | mean")
            for name, cells in t.items():
                print(f"{name} | " + " | ".join(f"{x:.1f}" for x in cells), flush=True)
    return results


if __name__ == "__main__":
    main()
