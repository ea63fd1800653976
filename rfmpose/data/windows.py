"""Instance windows: the depth and labels of the image region around each labelled instance,
which the detector and sensor models (:mod:`rfmpose.data.noise`) corrupt on the fly.

A window is the instance mask's bounding box grown by ``margin`` of its larger side (at least
``MIN_MARGIN_PX`` pixels) on every side, clipped to the image, and read every ``stride``-th
pixel along both axes, the stride chosen so that the mask keeps about ``target_pixels``
pixels (twice the points a sample draws, by default; the noise models then cost the same for near
and far objects). It keeps the depth (uint16 mm) and labels: 1 the instance, 2 another
labelled instance, 0 anything else (table, wall, distractors, no surface). A split's windows are cached in one ``.npz`` keyed like the crop
cache (``rfmpose.data.crops``); the instances are those of the crop set (same frames, order
and ``min_points`` rule), so window ``i`` and crop ``i`` are the same object.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.data.camera import Intrinsics, backproject
from rfmpose.data.crops import BOX_KEYS, FIELD_KEYS, MIN_POINTS, _crop, _Frame, _read_frame, mask_box, settings_hash
from rfmpose.data.frames import KINDS, detect_kind, frame_id, list_frames
from rfmpose.data.readers import load_mug_meta
from rfmpose.errors import UserError

#: Bump when the window layout changes.
WINDOW_VERSION = 1
MIN_MARGIN_PX = 8
THIS, OTHER, ELSE = 1, 2, 0


@dataclass(frozen=True)
class Window:
    """The image region around one instance.

    Attributes:
        depth: ``(h, w)`` uint16 depth in millimetres (0: no measurement).
        labels: ``(h, w)`` uint8: 1 the instance, 2 another labelled instance, 0 anything else.
        origin: ``(row, column)`` of the window's top-left pixel in the frame.
        intrinsics: The frame's camera.
        stride: Frame pixels between two window pixels.
    """

    depth: np.ndarray
    labels: np.ndarray
    origin: tuple[int, int]
    intrinsics: Intrinsics
    stride: int = 1

    @property
    def mask(self) -> np.ndarray:
        """The exact instance mask ``(h, w)`` bool."""
        return self.labels == THIS

    def points(self, depth_mm: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(M, 3)`` float32 of the mask's pixels with depth > 0."""
        k, (v0, u0), s = self.intrinsics, self.origin, self.stride
        # window pixel (r, c) is frame pixel (v0 + s r, u0 + s c)
        return backproject(depth_mm, mask, Intrinsics(k.fx / s, k.fy / s, (k.cx - u0) / s, (k.cy - v0) / s,
                                                      k.width, k.height))


def window_bounds(mask: np.ndarray, margin: float) -> tuple[int, int, int, int]:
    """``(v0, v1, u0, u1)`` of the mask's box grown by ``margin`` × its larger side, clipped."""
    v, u = np.nonzero(mask)
    grow = max(MIN_MARGIN_PX, int(round(margin * max(v.max() - v.min() + 1, u.max() - u.min() + 1))))
    h, w = mask.shape
    return max(v.min() - grow, 0), min(v.max() + 1 + grow, h), max(u.min() - grow, 0), min(u.max() + 1 + grow, w)


def frame_windows(frame: _Frame, min_points: int, margin: float,
                  target_pixels: int) -> list[tuple[Window, dict[str, Any]]]:
    """Windows and crop fields of a frame's labelled instances with at least ``min_points`` points."""
    out = []
    labelled = np.isin(frame.mask, np.asarray(frame.label["instance_ids"], np.int64))
    for j, inst in enumerate(frame.label["instance_ids"]):
        sel = frame.mask == int(inst)
        if int((sel & (frame.depth > 0)).sum()) < min_points:
            continue
        v0, v1, u0, u1 = window_bounds(sel, margin)
        s = max(1, int(round(np.sqrt(sel.sum() / target_pixels))))
        region = (slice(v0, v1, s), slice(u0, u1, s))
        labels = np.where(sel[region], THIS, np.where(labelled[region], OTHER, ELSE))
        window = Window(frame.depth[region].copy(), labels.astype(np.uint8), (int(v0), int(u0)), frame.intr, s)
        box = mask_box(sel)
        out.append((window, _crop(frame, np.zeros((0, 3), np.float32), j, 0, 1.0, int(inst), box, box)))
    return out


@dataclass
class WindowSet:
    """The windows of one split, concatenated, with the crop fields of each.

    Attributes:
        depth: ``(P,)`` uint16, every window's depth flattened, one after the other.
        labels: ``(P,)`` uint8, their labels.
        offsets: ``(n + 1,)`` int64 into ``depth`` and ``labels``.
        shapes: ``(n, 2)`` int64 window heights and widths.
        origins: ``(n, 2)`` int64 window origins (row, column).
        strides: ``(n,)`` int64 window strides.
        intrinsics: The split's camera.
        fields: Per-window crop fields (as :class:`~rfmpose.data.crops.CropSet`'s).
    """

    depth: np.ndarray
    labels: np.ndarray
    offsets: np.ndarray
    shapes: np.ndarray
    origins: np.ndarray
    strides: np.ndarray
    intrinsics: Intrinsics
    fields: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def window(self, i: int) -> Window:
        """Window ``i``."""
        a, b = self.offsets[i], self.offsets[i + 1]
        shape = tuple(int(x) for x in self.shapes[i])
        return Window(self.depth[a:b].reshape(shape), self.labels[a:b].reshape(shape),
                      (int(self.origins[i, 0]), int(self.origins[i, 1])), self.intrinsics,
                      int(self.strides[i]))


def _stack(windows: list[Window], fields: dict[str, list], intr: Intrinsics) -> WindowSet:
    sizes = [w.depth.size for w in windows]
    offsets = np.zeros(len(windows) + 1, np.int64)
    offsets[1:] = np.cumsum(sizes)
    cat = (lambda xs, dt: np.concatenate(xs) if xs else np.zeros(0, dt))
    return WindowSet(cat([w.depth.ravel() for w in windows], np.uint16),
                     cat([w.labels.ravel() for w in windows], np.uint8), offsets,
                     np.asarray([w.depth.shape for w in windows], np.int64).reshape(-1, 2),
                     np.asarray([w.origin for w in windows], np.int64).reshape(-1, 2),
                     np.asarray([w.stride for w in windows], np.int64), intr,
                     {k: np.asarray(v) for k, v in fields.items()})


def save_windowset(ws: WindowSet, path: Path) -> None:
    """Write a window set to ``path`` atomically."""
    from rfmpose.fileio import atomic_write

    k = ws.intrinsics
    with atomic_write(path, "wb") as fh:
        np.savez(fh, depth=ws.depth, labels=ws.labels, offsets=ws.offsets, shapes=ws.shapes,
                 origins=ws.origins, strides=ws.strides, intrinsics=np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height]),
                 **{f"f_{key}": v for key, v in ws.fields.items()})


def load_windowset(path: str | Path) -> WindowSet:
    """Read a window set written by :func:`save_windowset`."""
    with np.load(path, allow_pickle=False) as z:
        fx, fy, cx, cy, w, h = z["intrinsics"].tolist()
        fields = {k[2:]: z[k] for k in z.files if k.startswith("f_")}
        return WindowSet(z["depth"], z["labels"], z["offsets"], z["shapes"], z["origins"], z["strides"],
                         Intrinsics(fx, fy, cx, cy, int(w), int(h)), fields)


def build_windowset(split_dir: str | Path, kind: str | None = None, min_points: int = MIN_POINTS,
                    margin: float = 0.3, target_pixels: int = 1024, mug_meta: str | Path | None = None,
                    cache_dir: str | Path | None = None, progress: bool = True) -> WindowSet:
    """The windows of every labelled instance of a split folder, from the cache when it matches.

    Args:
        split_dir: The split folder.
        kind: ``real``, ``camera`` or ``synth``; detected from the path when None.
        min_points: Instances with fewer valid depth pixels are left out (as in the crop set).
        margin: Window margin, a fraction of the mask box's larger side.
        target_pixels: About how many pixels of the mask a window keeps (sets its stride).
        mug_meta: SPD's ``mug_meta.pkl`` (as for the crop set).
        cache_dir: Where the ``.npz`` goes; None = no cache.
        progress: Show a progress bar while reading frames.
    """
    split_dir = Path(split_dir)
    kind = kind or detect_kind(split_dir)
    frames = list_frames(split_dir)
    if not frames:
        raise UserError(f"no frames (*/NNNN_meta.txt) found in {split_dir}")
    settings = {"windows": WINDOW_VERSION, "kind": kind, "min_points": min_points, "margin": margin,
                "target_pixels": int(target_pixels),
                "mug_meta": str(mug_meta) if mug_meta else None}
    cache_file = None
    if cache_dir is not None:
        tag = f"{split_dir.parent.name}_{split_dir.name}"
        cache_file = Path(cache_dir) / f"windows_{tag}_{settings_hash(split_dir, frames, settings)}.npz"
        if cache_file.exists():
            try:
                return load_windowset(cache_file)
            except Exception:
                pass  # a corrupt cache is rebuilt
    windows, fields = _read_windows(frames, split_dir.name, kind, min_points, margin, int(target_pixels),
                                    load_mug_meta(mug_meta), progress)
    ws = _stack(windows, fields, KINDS[kind][1])
    print(f"[rfmpose.data] {split_dir}: {len(ws)} instance windows from {len(frames)} frames", file=sys.stderr)
    if cache_file is not None:
        save_windowset(ws, cache_file)
    return ws


def _read_windows(frames: list[Path], name: str, kind: str, min_points: int, margin: float, target_pixels: int,
                  mug_meta: dict | None, progress: bool) -> tuple[list[Window], dict[str, list]]:
    from rfmpose.progress import progress_bar

    windows, fields = [], {k: [] for k in (*FIELD_KEYS, *BOX_KEYS, "frame_id", "model")}
    for prefix in progress_bar(frames, f"windows of {name}", "frame", enabled=progress):
        depth, mask, label = _read_frame(prefix)
        frame = _Frame(depth, mask, label, KINDS[kind][1], frame_id(prefix, kind), mug_meta)
        for window, crop in frame_windows(frame, min_points, margin, target_pixels):
            windows.append(window)
            for k in fields:
                fields[k].append(crop[k])
    return windows, fields
