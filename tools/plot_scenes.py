"""Figure of rendered synthetic scenes with every object's axes and box drawn.

    python tools/plot_scenes.py [--root WORLD] [--out docs/figures/synth_scenes.png]
    python tools/plot_scenes.py --ckpt MODEL.ckpt --split test --out docs/figures/predictions.png

Without ``--root`` it generates a small world with colour images (seed 0, the default
generator) in a temporary folder. Top row: the shaded colour render with each labelled object's
axes (x red, y green, z blue, half the box side long) and its 3D box projected with the REAL275
intrinsics; bottom row: the noisy depth image the reader back-projects. With ``--ckpt`` the
model's estimate of every object (cropped from depth and mask as the reader does) is drawn too,
as dashed axes, so ground truth and prediction can be compared.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np


def project(points: np.ndarray, k) -> np.ndarray:
    return np.stack([points[:, 0] * k.fx / points[:, 2] + k.cx,
                     points[:, 1] * k.fy / points[:, 2] + k.cy], 1)


def predicted_poses(prefix: Path, estimator) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``{instance_id: (R, t)}`` estimated by ``estimator`` for the objects of one frame."""
    from rfmpose.categories import CATEGORIES
    from rfmpose.data.crops import crop_frame

    crops, _ = crop_frame(prefix, "synth")
    if not crops:
        return {}
    poses = estimator.estimate_batch([c["points"] for c in crops], [CATEGORIES[int(c["category"])] for c in crops])
    return {int(c["instance_id"]): (np.asarray(p["R"]), np.asarray(p["t"])) for c, p in zip(crops, poses)}


def draw(ax, prefix: Path, k, predicted: dict | None = None) -> None:
    from PIL import Image

    from rfmpose.categories import CATEGORIES
    from rfmpose.data.readers import read_frame_label

    ax.imshow(np.array(Image.open(f"{prefix}_color.png")))
    lab = read_frame_label(prefix)
    edges = [(0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7), (4, 5), (4, 6),
             (5, 7), (6, 7)]
    for j in range(len(lab["instance_ids"])):
        R, t = lab["rotations"][j], lab["translations"][j]
        size = lab["size"][j] * lab["scales"][j]
        corners = np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)]) * size
        c2 = project(corners @ R.T + t, k)
        for a, b in edges:
            ax.plot(c2[[a, b], 0], c2[[a, b], 1], color="white", lw=0.6, alpha=0.8)
        axes = np.vstack([np.zeros(3), np.diag(size / 2)]) @ R.T + t
        a2 = project(axes, k)
        for i, col in enumerate(("red", "lime", "deepskyblue")):
            ax.plot(a2[[0, i + 1], 0], a2[[0, i + 1], 1], color=col, lw=1.8)
        pred = (predicted or {}).get(int(lab["instance_ids"][j]))
        if pred is not None:
            p2 = project(np.vstack([np.zeros(3), np.diag(size / 2)]) @ pred[0].T + pred[1], k)
            for i, col in enumerate(("red", "lime", "deepskyblue")):
                ax.plot(p2[[0, i + 1], 0], p2[[0, i + 1], 1], color=col, lw=1.2, ls="--")
        name = CATEGORIES[lab["class_ids"][j] - 1]
        if name == "mug":
            name += " (handle)" if lab["handle_visibility"][j] else " (no handle)"
        ax.text(a2[0, 0], a2[0, 1] - 8, name, color="yellow", fontsize=6, ha="center", clip_on=True)
    ax.set_xlim(0, k.width)
    ax.set_ylim(k.height, 0)
    ax.set_axis_off()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", help="a world generated with color=true")
    ap.add_argument("--out", default="docs/figures/synth_scenes.png")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--ckpt", help="also draw this model's estimates (dashed axes)")
    ap.add_argument("--split", default="train", help="split of the generated world to show (train or test)")
    args = ap.parse_args()
    estimator = None
    if args.ckpt:
        from rfmpose import PoseEstimator

        estimator = PoseEstimator.from_checkpoint(args.ckpt)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rfmpose.data.camera import REAL_INTRINSICS
    from rfmpose.data.readers import read_depth

    with tempfile.TemporaryDirectory() as d:
        root = Path(args.root) if args.root else None
        if root is None:
            from rfmpose.data.synth import generate_world

            root = generate_world(Path(d) / "world", train_scenes=args.frames, test_scenes=args.frames,
                                  seq_count=0, frames_per_scene=1, test_frames_per_scene=1,
                                  color=True, seed=0, progress=False)
        prefixes = sorted((root / args.split).glob("*/*_color.png"))[: args.frames]
        if not prefixes:
            raise SystemExit(f"no _color.png frames in {root}/{args.split} (generate with color=true)")
        n = len(prefixes)
        fig, axs = plt.subplots(2, n, figsize=(3.6 * n, 5.6), squeeze=False)
        for i, p in enumerate(prefixes):
            prefix = Path(str(p)[: -len("_color.png")])
            predicted = predicted_poses(prefix, estimator) if estimator is not None else None
            draw(axs[0, i], prefix, REAL_INTRINSICS, predicted)
            axs[0, i].set_title(f"{prefix.parent.name}/{prefix.name}", fontsize=8)
            depth = read_depth(f"{prefix}_depth.png").astype(float) / 1000
            im = axs[1, i].imshow(np.where(depth > 0, depth, np.nan), cmap="viridis", vmin=0.2,
                                  vmax=np.nanpercentile(np.where(depth > 0, depth, np.nan), 95))
            axs[1, i].set_axis_off()
        fig.subplots_adjust(right=0.93, wspace=0.04, hspace=0.08)
        fig.colorbar(im, cax=fig.add_axes([0.945, 0.12, 0.01, 0.33]), label="depth (m)")
        what = "ground-truth (solid) and predicted (dashed) axes" if estimator is not None else "object axes"
        fig.suptitle(f"rfmpose synthetic NOCS world ({args.split}): colour render with {what} "
                     "(x red, y green, z blue) and noisy depth", fontsize=9)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=100, bbox_inches="tight")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
