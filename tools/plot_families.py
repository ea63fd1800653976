"""Figure of the shape families: sampled shapes of every family of every category.

    python tools/plot_families.py [--out docs/figures/shape_families.png] [--instances 2] [--seed 0]

One row per category, one column per family and instance (held-out families marked), each
shape drawn shaded in its NOCS frame (y up; the view from the front right, so a camera's lens
(+z) and a mug's handle (+x) face the reader). Shapes are drawn at their metric size, each panel
scaled to its shape.
"""

from __future__ import annotations

import argparse

import numpy as np


def draw(ax, mesh) -> None:
    """``mesh`` shaded on the 3D axes ``ax`` (our y up is the plot's z)."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    v = mesh.vertices[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])
    tris = v[mesh.triangles]
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    light = np.array([0.4, -0.7, 0.6]) / np.linalg.norm([0.4, -0.7, 0.6])
    shade = 0.35 + 0.65 * np.abs(normals @ light)
    base = np.array([0.35, 0.55, 0.8])
    colours = np.clip(shade[:, None] * base, 0, 1)
    colours[mesh.part_ids > 0] = np.clip(shade[mesh.part_ids > 0, None] * np.array([0.85, 0.45, 0.3]), 0, 1)
    ax.add_collection3d(Poly3DCollection(tris, facecolors=colours, edgecolors="none"))
    half = np.abs(v).max()
    ax.set_xlim(-half, half), ax.set_ylim(-half, half), ax.set_zlim(-half, half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=22, azim=-62)
    ax.set_axis_off()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/figures/shape_families.png")
    ap.add_argument("--instances", type=int, default=2, help="shapes drawn per family")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rfmpose.categories import CATEGORIES
    from rfmpose.data.meshes import make_mesh
    from rfmpose.data.shapes import FAMILIES

    cols = max(len(f) for f in FAMILIES.values()) * args.instances
    fig = plt.figure(figsize=(1.9 * cols, 2.0 * len(CATEGORIES)))
    for row, cat in enumerate(CATEGORIES):
        for j, (name, family) in enumerate(FAMILIES[cat].items()):
            for k in range(args.instances):
                col = j * args.instances + k
                ax = fig.add_subplot(len(CATEGORIES), cols, row * cols + col + 1, projection="3d")
                mesh = make_mesh(cat, np.random.default_rng([args.seed, row, j, k]), family=name)
                draw(ax, mesh)
                size = "×".join(f"{100 * s:.0f}" for s in mesh.extent)
                tag = {"heldout": " (held out)", "calibration": " (calibration)"}.get(family.role, "")
                ax.set_title(f"{cat} · {name}{tag}\n{size} cm", fontsize=7)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.93, wspace=0, hspace=0.3)
    fig.suptitle("Shape families (x × y × z extents; orange: the mug's handle part)", fontsize=10)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
