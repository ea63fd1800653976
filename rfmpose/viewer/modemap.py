"""The mode map: an object's K candidate rotations laid out in 2-D, so that its modes show at a
glance.

The points are placed by classical multidimensional scaling of the candidates' pairwise rotation
angles (about y only for a y-symmetric object), so that distances on the map approximate angles
between rotations: a mode is a blob, two modes are two blobs. Each point is coloured by the score
the ranker ranked it by, filled when it was kept (top ρ), hollow when dropped; the star is the
aggregate. Drawn with matplotlib (a dependency of rfmpose) into an RGB image for the panel.
"""

from __future__ import annotations

import numpy as np

from rfmpose.viewer.candidates import CandidateSet
from rfmpose.viewer.loading import rotation_distances
from rfmpose.viewer.scene import UNSCORED_COLOR, score_ranks, viridis


def embed(distances: np.ndarray, dims: int = 2) -> np.ndarray:
    """Classical multidimensional scaling: ``(n, dims)`` coordinates whose distances approximate
    the symmetric ``(n, n)`` ``distances``."""
    d2 = np.asarray(distances, np.float64) ** 2
    n = len(d2)
    centring = np.eye(n) - np.ones((n, n)) / n
    gram = -0.5 * centring @ d2 @ centring
    values, vectors = np.linalg.eigh(gram)
    top = np.argsort(values)[::-1][:dims]
    coords = vectors[:, top] * np.sqrt(np.clip(values[top], 0.0, None))
    return coords if coords.shape[1] == dims else np.pad(coords, ((0, 0), (0, dims - coords.shape[1])))


def mode_map(c: CandidateSet, aggregate: np.ndarray, symmetric: bool, modes: list[np.ndarray],
             rank_by: str = "rotation", size: tuple[float, float] = (3.8, 2.4)) -> np.ndarray:
    """The mode map of one object's candidates as an RGB image ``(H, W, 3)`` uint8.

    Args:
        c: The candidates.
        aggregate: ``(3, 3)`` the aggregated rotation.
        symmetric: Whether angles about the object's y axis are ignored.
        modes: Index arrays of the modes, largest first (numbered on the map).
        rank_by: ``rotation`` or ``translation``: whose scores and kept set are shown.
        size: Figure size in inches (at 100 dpi).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    keep = c.keep_rot if rank_by == "rotation" else c.keep_trans
    scores = c.score_rot if rank_by == "rotation" else c.score_trans
    colors = (viridis(score_ranks(scores)) if scores is not None else np.tile(UNSCORED_COLOR, (len(keep), 1))) / 255.0
    xy = embed(rotation_distances(np.concatenate([c.R, aggregate[None]]), symmetric))
    fig = Figure(figsize=size, dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.12, 0.17, 0.84, 0.7))
    ax.scatter(*xy[:-1][~keep].T, s=26, facecolors="none", edgecolors=colors[~keep], linewidths=1.2,
               label="dropped")
    ax.scatter(*xy[:-1][keep].T, s=30, c=colors[keep], edgecolors="black", linewidths=0.4, label="kept")
    ax.scatter(*xy[-1], s=160, marker="*", c="black", label="aggregate")
    for m, members in enumerate(modes[:6]):
        ax.annotate(str(m + 1), xy[members].mean(0), xytext=(6, 6), textcoords="offset points", fontsize=9,
                    fontweight="bold")
    ax.set_aspect("equal", adjustable="datalim")
    ax.tick_params(labelsize=7)
    ax.set_xlabel("≈ rotation angle (°)" + (", about y ignored" if symmetric else ""), fontsize=7)
    ax.set_title(f"modes of the {len(keep)} candidates (numbers: largest first)", fontsize=8)
    ax.legend(fontsize=6, loc="best", framealpha=0.7)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
