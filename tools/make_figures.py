"""The figures of docs/results.md that need trained models, rebuilt by one command:

    python tools/make_figures.py --fm RUN_FM/checkpoints/last.ckpt --ppo RUN_PPO/checkpoints/last.ckpt

- ``docs/figures/speed_accuracy.png``: 5°2cm against objects/s for H ∈ {5, 10, 20} and
  K ∈ {10, 30, 50} (stage 1, mean aggregation), accuracy and speed measured in this run;
- ``docs/figures/value_vs_error.png``: the critic's V_rot / V_trans of every candidate against
  its true rotation / translation error (stage 2 policy, test split);
- ``docs/figures/so3_candidates.png``: the candidates' rotations before (flow) and after RL for
  a symmetric and an asymmetric test object, as the directions of the object's y and x axes on
  a Mollweide projection.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from rfmpose.categories import CATEGORIES  # noqa: E402
from rfmpose.cli import compose_config  # noqa: E402
from rfmpose.machine import describe  # noqa: E402
from rfmpose.metrics.errors import pose_errors  # noqa: E402
from rfmpose.metrics.pose_accuracy import PoseAccuracy  # noqa: E402
from rfmpose.registry import build  # noqa: E402
from rfmpose.inference.checkpoints import load_pose_model  # noqa: E402


def speed_accuracy(fm, batches, out: str) -> None:
    """Accuracy and throughput of the flow at several H and K, one plot."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for k, marker in ((10, "o"), (30, "s"), (50, "^")):
        xs, ys = [], []
        for h in (5, 10, 20):
            metric = PoseAccuracy()
            n, t0 = 0, time.perf_counter()
            for i, b in enumerate(batches):
                est = fm.estimate(b, {"num_candidates": k, "steps": h, "ranker": "none", "aggregator": "mean"}, generator=torch.Generator().manual_seed(i))
                metric.update(est, b)
                n += b["points"].shape[0]
            xs.append(n / (time.perf_counter() - t0))
            ys.append(100 * metric.summary()["mean"]["5deg2cm"])
            ax.annotate(f"H={h}", (xs[-1], ys[-1]), textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax.plot(xs, ys, marker=marker, label=f"K = {k}")
    ax.set_xlabel("objects / s (batches of 32, this CPU)")
    ax.set_ylabel("5°2cm accuracy (%)")
    ax.set_title("Speed–accuracy trade-off (stage 1, mean aggregation)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.text(0.01, 0.01, describe(), fontsize=6, color="gray")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def value_vs_error(ppo, batches, out: str) -> None:
    """Scatter of critic values against true errors, every candidate of the test split."""
    vr, vt, er, et = [], [], [], []
    for i, b in enumerate(batches):
        c = ppo.sample(b["points"], 50, 20, generator=torch.Generator().manual_seed(i), score=True)
        bsz, k = c["v_rot"].shape
        rep = lambda v: v[:, None].expand(bsz, k, *v.shape[1:])  # noqa: E731
        rot_err, trans_err = pose_errors(c["R"], c["t"], rep(b["R"]), rep(b["t"]), rep(b["category"]), rep(b["handle_visible"]))
        vr.append(c["v_rot"].flatten())
        vt.append(c["v_trans"].flatten())
        er.append(rot_err.flatten())
        et.append(trans_err.flatten())
    vr, vt, er, et = (torch.cat(x).numpy() for x in (vr, vt, er, et))
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    for ax, v, e, name, unit, head in ((axes[0], vr, er, "rotation", "°", "V_rot"), (axes[1], vt, et, "translation", "cm", "V_trans")):
        ax.scatter(e, v, s=2, alpha=0.25, c=np.clip(e, 0, np.percentile(e, 95)), cmap="viridis")
        rho = np.corrcoef(np.argsort(np.argsort(v)), np.argsort(np.argsort(-e)))[0, 1]
        ax.set_xscale("log")
        ax.set_xlabel(f"true {name} error ({unit}, log)")
        ax.set_ylabel(f"{head}(s_H−1)")
        ax.set_title(f"{name}: Spearman(V, −error) = {rho:.2f}")
        ax.grid(alpha=0.3)
    fig.suptitle(f"Critic value vs error, {len(vr)} candidates (stage 2, test split)")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def _mollweide(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lon = np.arctan2(vectors[:, 0], vectors[:, 2])
    lat = np.arcsin(np.clip(vectors[:, 1], -1, 1))
    return lon, lat


def so3_candidates(fm, ppo, dataset, out: str) -> None:
    """Candidate rotations (object y and x axes) of one symmetric and one asymmetric object."""
    picks = {}
    for idx in range(len(dataset)):
        cat = CATEGORIES[int(dataset[idx]["category"])]
        if cat == "bottle" and "symmetric" not in picks:
            picks["symmetric"] = idx
        if cat == "camera" and "asymmetric" not in picks:
            picks["asymmetric"] = idx
        if len(picks) == 2:
            break
    fig = plt.figure(figsize=(10, 6.5))
    for row, (kind, idx) in enumerate(picks.items()):
        sample = dataset[idx]
        b = {k: (v[None] if torch.is_tensor(v) else [v]) for k, v in sample.items()}
        g = torch.Generator().manual_seed(0)
        flow = fm.sample(b["points"], 100, 20, generator=g)["R"][0]
        g = torch.Generator().manual_seed(0)
        rl = ppo.sample(b["points"], 100, 20, generator=g)["R"][0]
        gt = b["R"][0]
        for col, axis in enumerate((1, 0)):
            ax = fig.add_subplot(2, 2, 2 * row + col + 1, projection="mollweide")
            for rots, color, label in ((flow, "#e0a030", "flow (stage 1)"), (rl, "#3060c0", "RL (stage 2)")):
                lon, lat = _mollweide(rots[:, :, axis].numpy())
                ax.scatter(lon, lat, s=6, alpha=0.5, color=color, label=label)
            lon, lat = _mollweide(gt[None, :, axis].numpy())
            ax.scatter(lon, lat, s=80, facecolors="none", edgecolors="green", linewidths=2, label="ground truth")
            name = "y (symmetry/up) axis" if axis == 1 else "x axis"
            ax.set_title(f"{kind}: {CATEGORIES[int(sample['category'])]}, object {name}", fontsize=9)
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=6)
            if row == 0 and col == 0:
                ax.legend(fontsize=7, loc="lower left")
    fig.suptitle("Candidate rotations (100 per object) in the camera frame")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fm", required=True)
    parser.add_argument("--ppo", required=True)
    parser.add_argument("--out-dir", default="docs/figures")
    parser.add_argument("--max-batches", type=int, default=None)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the data")
    args = parser.parse_args(argv)
    cfg = compose_config("eval", args.overrides)
    dm = build("datamodule", cfg.data)
    dm.prepare_data()
    dm.setup("test")
    batches = [b for i, b in enumerate(dm.test_dataloader()) if args.max_batches is None or i < args.max_batches]
    fm, _ = load_pose_model(args.fm, expect_stage="fm", option="--fm")
    ppo, _ = load_pose_model(args.ppo, expect_stage="ppo", option="--ppo")
    os.makedirs(args.out_dir, exist_ok=True)
    with torch.no_grad():
        speed_accuracy(fm, batches, os.path.join(args.out_dir, "speed_accuracy.png"))
        value_vs_error(ppo, batches, os.path.join(args.out_dir, "value_vs_error.png"))
        so3_candidates(fm, ppo, dm.test_dataloader().dataset, os.path.join(args.out_dir, "so3_candidates.png"))
    print(f"wrote {args.out_dir}/speed_accuracy.png, value_vs_error.png, so3_candidates.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
