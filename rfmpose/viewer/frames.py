"""Depth frames of a run: where they are on disk and their point clouds (colour where there is one).

A frame id (``synth/test/scene_1/0000``, ``Real/test/scene_1/0000``, ``CAMERA/val/...``) names a
frame under the run's data root; a tracking run names its sequence folder. The frame's files are
``PREFIX_depth.png`` (millimetres) and, where the world has it, ``PREFIX_color.png``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rfmpose.data.camera import Intrinsics, backproject
from rfmpose.data.frames import KINDS

#: Most points of a frame's cloud sent to the browser (a 640×480 depth image has 307,200).
MAX_FRAME_POINTS = 60_000


@dataclass
class FrameCloud:
    """A depth image's cloud.

    Attributes:
        points: ``(M, 3)`` float32, camera frame, metres.
        colors: ``(M, 3)`` uint8 RGB from the colour image, or None (no colour image).
    """

    points: np.ndarray
    colors: np.ndarray | None


def intrinsics_of(frame_id: str) -> Intrinsics:
    """The intrinsics of a frame id's source (its first part: ``Real``, ``CAMERA``, ``synth``)."""
    first = frame_id.split("/", 1)[0]
    for source, intr in KINDS.values():
        if source == first:
            return intr
    return KINDS["real"][1]


def find_frame(root: str | Path | None, frame_id: str) -> Path | None:
    """The prefix (``.../scene_1/0000``) of a frame id under a data root, or None if its depth
    image is not there. A synthetic world's ids start with ``synth/``, which is not a folder."""
    if root is None:
        return None
    root = Path(str(root)).expanduser()
    parts = frame_id.split("/")
    for rel in (parts[1:], parts):
        prefix = root.joinpath(*rel) if rel else None
        if prefix is not None and Path(f"{prefix}_depth.png").is_file():
            return prefix
    return None


def read_frame_cloud(prefix: Path, intr: Intrinsics, max_points: int = MAX_FRAME_POINTS) -> FrameCloud:
    """The cloud of every pixel with depth of ``PREFIX_depth.png``, subsampled to ``max_points``
    (a fixed stride, so that the same frame always gives the same points), coloured from
    ``PREFIX_color.png`` when the frame has one of the same size.

    Raises:
        UserError: An unreadable depth image.
    """
    from rfmpose.data.readers import read_depth

    depth = read_depth(f"{prefix}_depth.png")
    valid = depth > 0
    points = backproject(depth, valid, intr)
    colors = _colors(Path(f"{prefix}_color.png"), valid)
    step = max(1, int(np.ceil(len(points) / max_points)))
    return FrameCloud(points[::step], None if colors is None else colors[::step])


def _colors(path: Path, valid: np.ndarray) -> np.ndarray | None:
    """RGB of the valid pixels (in :func:`backproject`'s order), or None without a usable image."""
    if not path.is_file():
        return None
    from PIL import Image

    try:
        with Image.open(path) as img:
            rgb = np.asarray(img.convert("RGB"))
    except OSError:
        return None
    if rgb.shape[:2] != valid.shape:
        return None
    v, u = np.nonzero(valid)
    return rgb[v, u]


def depth_colors(points: np.ndarray) -> np.ndarray:
    """Grey shades by distance (near: darker) for a cloud without a colour image, so that depth
    reads at a glance."""
    if len(points) == 0:
        return np.zeros((0, 3), np.uint8)
    z = points[:, 2]
    low, high = np.percentile(z, [2, 98])
    shade = np.clip((z - low) / max(high - low, 1e-6), 0.0, 1.0)
    grey = (125 + 90 * shade).astype(np.uint8)
    return np.stack([grey, grey, grey + 8], 1).astype(np.uint8)
