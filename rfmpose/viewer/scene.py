"""The viser scene of a run: clouds, boxes with axes, candidate triads, trajectories.

Everything is drawn in the camera frame (x right, y down, z forward; the scene's up is −y).
Scene node names are fixed, so that a page's scene tree says what it shows (the tests and
``--screenshot`` read it from the browser):

- ``/frame/cloud``: the depth image's cloud;
- ``/objects/<i>/cloud``, ``/objects/<i>/truth``, ``/objects/<i>/estimate``, ``/objects/<i>/label``:
  object ``i``'s cloud, its true and estimated boxes (edges and axes), its error;
- ``/candidates/triad_<k>``, ``/candidates/tips``, ``/candidates/aggregate``: the selected
  object's K candidates, the tips of their axes and the aggregate;
- ``/tracks/<i>/path``, ``/tracks/<i>/lost_<f>``, ``/tracks/<i>/reinit_<f>``: tracking.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rfmpose.viewer.frames import FrameCloud, depth_colors
from rfmpose.viewer.loading import ObjectView

#: Colours (RGB) of the legend.
TRUTH_COLOR = (40, 180, 90)
ESTIMATE_COLOR = (255, 140, 0)
FAILURE_COLOR = (220, 40, 60)
AXIS_COLORS = ((230, 50, 50), (40, 170, 60), (50, 90, 230))
LOST_COLOR = (220, 40, 60)
REINIT_COLOR = (240, 190, 0)
#: Object colours: its cloud and trajectory (none of them close to the boxes' colours).
OBJECT_COLORS = ((31, 119, 180), (148, 103, 189), (23, 190, 207), (227, 119, 194), (140, 86, 75),
                 (188, 189, 34), (57, 59, 121), (0, 128, 128))
#: Viridis at 0, 0.25, 0.5, 0.75, 1: the candidates' colour scale (worst → best score).
VIRIDIS = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], np.float64)
UNSCORED_COLOR = (120, 120, 140)

#: Box edges as pairs of corner indices (corners in the order of :func:`box_corners`).
BOX_EDGES = ((0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7))


def object_color(index: int) -> tuple[int, int, int]:
    """The colour of object ``index`` (its cloud and trajectory)."""
    return OBJECT_COLORS[index % len(OBJECT_COLORS)]


def rgb_hex(color: tuple[int, int, int]) -> str:
    """``#rrggbb`` of an RGB triple."""
    return "#" + "".join(f"{int(c):02x}" for c in color)


def viridis(values: np.ndarray) -> np.ndarray:
    """``(n, 3)`` uint8 colours of ``values`` in [0, 1] on the viridis scale."""
    x = np.clip(np.asarray(values, np.float64), 0.0, 1.0) * (len(VIRIDIS) - 1)
    low = np.minimum(np.floor(x).astype(int), len(VIRIDIS) - 2)
    frac = (x - low)[:, None]
    return (VIRIDIS[low] * (1 - frac) + VIRIDIS[low + 1] * frac).round().astype(np.uint8)


def score_ranks(scores: np.ndarray) -> np.ndarray:
    """Scores mapped to their rank in [0, 1] (0: the worst, 1: the best; ties share a rank), so
    that the colours spread over the scale however the scores are distributed."""
    scores = np.asarray(scores, np.float64)
    if len(scores) < 2:
        return np.ones_like(scores)
    order = np.searchsorted(np.sort(scores), scores, side="right") - 1
    return order / (len(scores) - 1)


def box_corners(R: np.ndarray, t: np.ndarray, size: np.ndarray) -> np.ndarray:
    """The 8 corners ``(8, 3)`` of a box of sides ``size`` at pose ``(R, t)``."""
    signs = np.array([(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    return (signs * (np.asarray(size) / 2.0)) @ np.asarray(R).T + np.asarray(t)


def axes_segments(R: np.ndarray, t: np.ndarray, length: float) -> np.ndarray:
    """``(3, 2, 3)`` segments from ``t`` along the columns of ``R`` (x, y, z)."""
    t = np.asarray(t, np.float64)
    return np.stack([np.stack([t, t + length * np.asarray(R)[:, a]]) for a in range(3)])


def box_with_axes(R: np.ndarray, t: np.ndarray, size: np.ndarray,
                  color: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Segments ``(15, 2, 3)`` and colours of a box's 12 edges (``color``) and its 3 axes (x, y, z
    in red, green, blue; each half the box's side, so they end on its faces)."""
    corners = box_corners(R, t, size)
    edges = np.stack([corners[[a, b]] for a, b in BOX_EDGES])
    t = np.asarray(t, np.float64)
    axes = np.stack([np.stack([t, t + np.asarray(R)[:, a] * size[a] / 2.0]) for a in range(3)])
    colors = line_vertex_colors(np.array([color] * 12 + list(AXIS_COLORS)))[:, None].repeat(2, 1)
    return np.concatenate([edges, axes]), colors


def line_vertex_colors(colors: np.ndarray) -> np.ndarray:
    """sRGB colours as viser's lines need them per vertex: its line material takes vertex colours
    as linear and converts them to sRGB on output, which would wash them out (a single colour
    per node is converted correctly)."""
    return np.round(255.0 * (np.asarray(colors, np.float64) / 255.0) ** 2.2).astype(np.uint8)


class SceneDrawer:
    """Draws a run's pieces into a viser server's scene and removes them again.

    Args:
        server: A ``viser.ViserServer``.
    """

    GROUPS = ("frame", "objects", "candidates", "tracks")

    def __init__(self, server: Any) -> None:
        self.server = server
        self.nodes: dict[str, dict[str, Any]] = {group: {} for group in self.GROUPS}
        self.roots: dict[str, Any] = {}
        self.texts: dict[str, str] = {}

    def _add(self, group: str, name: str, handle: Any) -> None:
        self.nodes[group][name] = handle

    def clear(self, group: str) -> None:
        """Remove every node of a group (``frame``, ``objects``, ``candidates``, ``tracks``): its
        root ``/<group>`` goes, with everything under it (the per-object frames included)."""
        if group in self.roots:
            self.roots[group].remove()
        self.roots[group] = self.server.scene.add_frame(f"/{group}", show_axes=False)
        self.nodes[group] = {}

    def names(self) -> list[str]:
        """Scene names of everything drawn now."""
        return [name for group in self.nodes.values() for name in group]

    def glyphs(self) -> int:
        """Characters (not counting spaces) of the labels drawn now."""
        drawn = [name for group in self.nodes.values() for name in group if name in self.texts]
        return sum(len("".join(self.texts[name].split())) for name in drawn)

    def frame(self, cloud: FrameCloud | None) -> None:
        """The depth image's cloud (its colours, else grey by distance)."""
        self.clear("frame")
        if cloud is None or len(cloud.points) == 0:
            return
        colors = cloud.colors if cloud.colors is not None else depth_colors(cloud.points)
        name = "/frame/cloud"
        self._add("frame", name, self.server.scene.add_point_cloud(
            name, cloud.points, colors, point_size=0.002, point_shape="circle"))

    def objects(self, objects: list[ObjectView], max_rot_err: float, max_trans_err: float) -> None:
        """Each object's cloud, true box, estimated box (red when it fails) and error label."""
        self.clear("objects")
        scene = self.server.scene
        for obj in objects:
            base = f"/objects/{obj.index}"
            if obj.cloud is not None and len(obj.cloud) and obj.status != "lost":
                self._add("objects", f"{base}/cloud", scene.add_point_cloud(
                    f"{base}/cloud", obj.cloud, object_color(obj.slot), point_size=0.0025, point_shape="circle"))
            if obj.truth is not None and obj.truth.size is not None:
                segs, colors = box_with_axes(obj.truth.R, obj.truth.t, obj.truth.size, TRUTH_COLOR)
                self._add("objects", f"{base}/truth", scene.add_line_segments(
                    f"{base}/truth", segs, colors, thickness=2.0, thickness_units="screen"))
            failed = obj.failed(max_rot_err, max_trans_err)
            segs, colors = box_with_axes(obj.estimate.R, obj.estimate.t, obj.box_size(),
                                         FAILURE_COLOR if failed else ESTIMATE_COLOR)
            self._add("objects", f"{base}/estimate", scene.add_line_segments(
                f"{base}/estimate", segs, colors, thickness=3.0 if failed else 2.0, thickness_units="screen"))
            self.texts[f"{base}/label"] = object_label(obj)
            self._add("objects", f"{base}/label", scene.add_label(
                f"{base}/label", object_label(obj), position=_label_position(obj), anchor="bottom-center",
                font_screen_scale=0.85))

    def candidates(self, obj: ObjectView, rank_by: str = "rotation") -> None:
        """The selected object's candidates as triads at their poses, coloured by the score they
        were ranked by (``rank_by``: ``rotation`` or ``translation``), the kept top ρ thick and the
        rest thin and faded; the tips of their axes in x/y/z colours (a mode is a cluster of
        tips); the aggregate as a thick triad."""
        self.clear("candidates")
        c = obj.candidates
        if c is None:
            return
        scene = self.server.scene
        keep = c.keep_rot if rank_by == "rotation" else c.keep_trans
        scores = c.score_rot if rank_by == "rotation" else c.score_trans
        colors = viridis(score_ranks(scores)) if scores is not None else np.tile(UNSCORED_COLOR, (len(keep), 1))
        length = 0.6 * float(np.max(obj.box_size()))
        for k in np.argsort(keep.astype(int), kind="stable"):  # the kept ones last, drawn on top
            color = colors[k] if keep[k] else (0.4 * colors[k] + 0.6 * 235).astype(np.uint8)
            name = f"/candidates/triad_{k}"
            self._add("candidates", name, scene.add_line_segments(
                name, axes_segments(c.R[k], c.t[k], length), np.asarray(color, np.uint8),
                thickness=2.5 if keep[k] else 1.0, thickness_units="screen"))
        tips = np.concatenate([c.t + length * c.R[:, :, a] for a in range(3)])
        tip_colors = np.repeat(np.array(AXIS_COLORS, np.uint8), len(c.R), axis=0)
        self._add("candidates", "/candidates/tips", scene.add_point_cloud(
            "/candidates/tips", tips, tip_colors, point_size=0.0022, point_shape="circle"))
        self._add("candidates", "/candidates/aggregate", scene.add_line_segments(
            "/candidates/aggregate", axes_segments(obj.estimate.R, obj.estimate.t, 1.25 * length),
            line_vertex_colors(np.array(AXIS_COLORS))[:, None].repeat(2, 1), thickness=6.0, thickness_units="screen"))

    def tracks(self, track: Any, upto: int) -> None:
        """Each instance's estimated trajectory up to frame ``upto``, and its lost / re-initialised
        markers so far."""
        self.clear("tracks")
        scene = self.server.scene
        for key, (frames, positions) in track.paths.items():
            i = track.keys.index(key)
            shown = frames <= upto
            pairs = np.nonzero(shown[1:] & (np.diff(frames) == 1))[0]
            if len(pairs):
                segs = np.stack([positions[pairs], positions[pairs + 1]], 1)
                name = f"/tracks/{i}/path"
                self._add("tracks", name, scene.add_line_segments(
                    name, segs, object_color(i), thickness=2.5, thickness_units="screen"))
        for frame, key, kind, position in track.events:
            if frame > upto:
                continue
            name = f"/tracks/{track.keys.index(key)}/{kind}_{frame}"
            color = LOST_COLOR if kind == "lost" else REINIT_COLOR
            self._add("tracks", name, scene.add_icosphere(name, radius=0.008, color=color, position=position))


def object_label(obj: ObjectView) -> str:
    """``mug #3  12.4° 3.1 cm`` (the error, where there is ground truth)."""
    text = obj.name
    if obj.status == "lost":
        return f"{text} (lost)"
    if obj.rot_err is not None and obj.trans_err is not None:
        text += f"  {obj.rot_err:.1f}° {obj.trans_err:.1f} cm"
    if obj.reinit:
        text += " (re-init)"
    return text


def _label_position(obj: ObjectView) -> np.ndarray:
    """Above the estimated box (the scene's up is −y)."""
    corners = box_corners(obj.estimate.R, obj.estimate.t, obj.box_size())
    top = corners[:, 1].min()
    return np.array([obj.estimate.t[0], top - 0.01, obj.estimate.t[2]])
