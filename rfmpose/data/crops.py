"""Object crops of SPD-layout frames, and crop sets: every crop of a split, cached on disk.

For each frame and each labelled instance the object cloud is the back-projection of the mask ∧
depth > 0 pixels; instances with fewer than ``min_points`` points are skipped and counted in a
summary line. Cropped clouds are cached per split in one ``.npz`` keyed by a hash of the reader
settings and of the files read (modification time and size of every file, the bytes of the
small ones), so training never re-reads images and an edited frame is never served stale.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, NamedTuple

import numpy as np

from rfmpose.categories import CATEGORIES
from rfmpose.data.camera import Intrinsics, backproject
from rfmpose.data.detections import find_detection, match_instance, read_detections
from rfmpose.data.frames import KINDS, detect_kind, frame_id, list_frames
from rfmpose.data.readers import load_mug_meta, read_depth, read_frame_label, read_mask
from rfmpose.errors import UserError

#: Bump when the cache layout or crop semantics change.
CACHE_VERSION = 3
MIN_POINTS = 50
MUG_CLASS_ID = CATEGORIES.index("mug") + 1

#: Per-crop fields of a :class:`CropSet` besides ``frame_id`` and ``model``.
FIELD_KEYS = ("R", "t", "size", "scale", "category", "handle_visible", "instance_id", "score")
#: Optional crop fields: the 2D boxes ``(y1, x1, y2, x2)`` of the mask the crop was cut from and
#: of its ground-truth instance's mask (what NOCS-format result files hold).
BOX_KEYS = ("bbox", "gt_bbox")


def mask_box(mask: np.ndarray) -> np.ndarray:
    """The box ``(y1, x1, y2, x2)`` of a boolean mask's pixels, ``y2`` and ``x2`` one past the
    last row and column (Mask R-CNN's and NOCS's boxes); zeros for an empty mask."""
    rows, cols = np.flatnonzero(np.any(mask, 1)), np.flatnonzero(np.any(mask, 0))
    if not len(rows):
        return np.zeros(4, np.int32)
    return np.array([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1], np.int32)


def instance_boxes(mask: np.ndarray, ids: Iterable[int]) -> dict[int, tuple[np.ndarray, int]]:
    """The :func:`mask_box` and pixel count of each id of an instance-id map, from one pass over
    the image (an absent id: a zero box and 0 pixels)."""
    ids = [int(i) for i in ids]
    if mask.dtype.kind == "u" and mask.dtype.itemsize <= 2:  # a lookup table beats np.isin
        lut = np.zeros(1 << (8 * mask.dtype.itemsize), bool)
        lut[[i for i in ids if 0 <= i < len(lut)]] = True
        ys, xs = np.nonzero(lut[mask])
    else:
        ys, xs = np.nonzero(np.isin(mask, ids))
    values = mask[ys, xs]
    boxes = {}
    for i in ids:
        hit = values == i
        y, x = ys[hit], xs[hit]
        boxes[i] = ((np.array([y[0], x.min(), y[-1] + 1, x.max() + 1], np.int32), len(y)) if len(y)
                    else (np.zeros(4, np.int32), 0))
    return boxes


def instance_cloud(depth_mm: np.ndarray, mask: np.ndarray, inst: int, box: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """:func:`~rfmpose.data.camera.backproject` of ``mask == inst`` read in its ``box`` only
    (the same points, in the same order, as from the whole image)."""
    y1, x1, y2, x2 = (int(v) for v in box)
    return backproject(depth_mm[y1:y2, x1:x2], mask[y1:y2, x1:x2] == inst, intr, (y1, x1))


# -- crops of one frame ------------------------------------------------------------------------
class _Frame(NamedTuple):
    """What the crops of one frame are made from."""

    depth: np.ndarray
    mask: np.ndarray
    label: dict[str, Any]
    intr: Intrinsics
    fid: str
    mug_meta: dict | None


def _read_images(prefix: Path) -> tuple[np.ndarray, np.ndarray]:
    depth = read_depth(f"{prefix}_depth.png")
    mask = read_mask(f"{prefix}_mask.png")
    if depth.shape != mask.shape:
        raise UserError(f"{prefix}_depth.png is {depth.shape} but {prefix}_mask.png is {mask.shape}")
    return depth, mask


def _read_frame(prefix: Path) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    return (*_read_images(prefix), read_frame_label(prefix))


def _instance_pose(label: dict, j: int, mug_meta: dict | None) -> tuple[np.ndarray, ...]:
    R = np.asarray(label["rotations"][j], np.float64)
    t = np.asarray(label["translations"][j], np.float64)
    s = float(label["scales"][j])
    nocs = np.asarray(label["size"][j], np.float64)
    if mug_meta is not None and int(label["class_ids"][j]) == MUG_CLASS_ID:
        model = label["model_list"][j]
        if model in mug_meta:
            # SPD moved mug origins onto the symmetry axis: T ← T − s R T0, s ← s / s0. Undo it,
            # so that the origin is the bounding-box centre as for every other category.
            T0, s0 = np.asarray(mug_meta[model][0], np.float64), float(mug_meta[model][1])
            s = s * s0
            t = t + s * R @ T0
    return R, t, s, nocs


def _crop(frame: _Frame, points: np.ndarray, j: int | None, class_id: int, score: float,
          inst_id: int, bbox: np.ndarray, gt_bbox: np.ndarray | None = None) -> dict[str, Any]:
    """The crop of labelled instance ``j``, or (``j`` None) an unmatched detection of ``class_id``,
    cut out by a mask of box ``bbox`` (``gt_bbox``: the instance's own mask box, None: found here)."""
    if j is None:
        R, t, s, nocs = np.eye(3), np.zeros(3), 0.0, np.zeros(3)
        cls, handle, model, gt_bbox = class_id, True, "", np.zeros(4, np.int32)
    else:
        label = frame.label
        R, t, s, nocs = _instance_pose(label, j, frame.mug_meta)
        cls = int(label["class_ids"][j])
        handle = bool(label["handle_visibility"][j]) if cls == MUG_CLASS_ID else True
        model = str(label["model_list"][j])
        if gt_bbox is None:
            gt_bbox = mask_box(frame.mask == int(label["instance_ids"][j]))
    return {
        "points": points, "R": R.astype(np.float32), "t": t.astype(np.float32),
        "size": (nocs * s).astype(np.float32), "scale": np.float32(s),
        "category": np.int64(cls - 1), "handle_visible": bool(handle), "frame_id": frame.fid,
        "instance_id": np.int64(inst_id), "score": np.float32(score), "model": model,
        "bbox": bbox, "gt_bbox": gt_bbox,
    }


def _label_crops(frame: _Frame, min_points: int, min_pixels: int) -> tuple[list[dict[str, Any]], int]:
    """Crops of the labelled instances' masks."""
    crops, skipped = [], 0
    boxes = instance_boxes(frame.mask, frame.label["instance_ids"])
    for j, inst in enumerate(frame.label["instance_ids"]):
        box, pixels = boxes[int(inst)]
        if min_pixels and pixels < min_pixels:
            continue
        pts = instance_cloud(frame.depth, frame.mask, int(inst), box, frame.intr)
        if len(pts) < min_points:
            skipped += 1
            continue
        crops.append(_crop(frame, pts, j, 0, 1.0, int(inst), box, box))
    return crops, skipped


def _detection_crops(frame: _Frame, prefix: Path, detections: Path,
                     min_points: int) -> tuple[list[dict[str, Any]], int]:
    """Crops of the predicted masks in the frame's file of ``detections``."""
    det_path = find_detection(Path(detections), prefix)
    if det_path is None:
        raise UserError(f"no detection file results_*{prefix.parent.name}_{prefix.name}.pkl "
                        f"in {detections} for frame {prefix}")
    masks, det_classes, scores = read_detections(det_path, frame.depth.shape)
    crops, skipped = [], 0
    for d in range(masks.shape[-1]):
        det_cls = int(det_classes[d])
        m = masks[..., d]
        pts = backproject(frame.depth, m, frame.intr)
        if len(pts) < min_points:
            skipped += 1
            continue
        best = match_instance(frame.label, frame.mask, m, det_cls)
        inst_id = int(frame.label["instance_ids"][best]) if best is not None else -1
        crops.append(_crop(frame, pts, best, det_cls, float(scores[d]), inst_id, mask_box(m)))
    return crops, skipped


def unlabelled_crops(prefix: Path, fid: str, intr: Intrinsics, min_points: int = MIN_POINTS,
                     min_pixels: int = 0) -> tuple[list[dict[str, Any]], int]:
    """Crops of a frame without a label file: the instances its ``_meta.txt`` lists (of the
    six categories) in its mask, with their cloud, category and instance id, and no pose or size
    (what a robot's segmenter gives). Returns the crops and the instances skipped for too few points."""
    from rfmpose.data.readers import read_meta

    depth, mask = _read_images(prefix)
    instances = [(int(inst), cls - 1, model) for inst, cls, model in read_meta(f"{prefix}_meta.txt")
                 if 1 <= cls <= len(CATEGORIES)]  # not distractor or background entries
    return mask_crops(depth, mask, instances, intr, fid, min_points, min_pixels)


def mask_crops(depth_mm: np.ndarray, mask: Any, instances: Iterable[tuple[int, int, str]], intr: Intrinsics,
               fid: str, min_points: int = MIN_POINTS, min_pixels: int = 0) -> tuple[list[dict[str, Any]], int]:
    """Crops of instances ``(instance id, category index, model name)`` in a frame without labels.

    Args:
        depth_mm: Depth in millimetres ``(H, W)`` (0: no measurement).
        mask: An instance-id map ``(H, W)`` or a mapping of instance id → boolean mask ``(H, W)``.
        instances: The instances to crop.
        intr: The camera.
        fid: The frame id of the crops.
        min_points: An instance with fewer valid depth points is skipped (and counted).
        min_pixels: An instance with fewer mask pixels is left out (not counted).

    Returns:
        The crops (points, category, instance id, ...) and the count skipped for too few points.
    """
    crops, skipped = [], 0
    instances = list(instances)
    boxes = None if isinstance(mask, Mapping) else instance_boxes(mask, [inst for inst, _, _ in instances])
    for inst, category, model in instances:
        if boxes is None:
            sel = np.asarray(mask.get(inst, False), bool)
            pixels = int(sel.sum())
        else:
            box, pixels = boxes[int(inst)]
        if min_pixels and pixels < min_pixels:
            continue
        pts = backproject(depth_mm, sel, intr) if boxes is None else instance_cloud(depth_mm, mask, int(inst), box, intr)
        if len(pts) < min_points:
            skipped += 1
            continue
        crops.append({"points": pts, "category": np.int64(category), "handle_visible": True, "frame_id": fid,
                      "instance_id": np.int64(inst), "score": np.float32(1.0), "model": model})
    return crops, skipped


def crop_frame(
    prefix: Path,
    kind: str,
    min_points: int = MIN_POINTS,
    detections: Path | None = None,
    mug_meta: dict | None = None,
    min_pixels: int = 0,
    intrinsics: Intrinsics | None = None,
) -> tuple[list[dict[str, Any]], int]:
    """Object crops of one frame and the number of instances skipped for too few points.

    Each crop holds the full cloud ``points (M, 3)`` plus the sample fields of the contract
    (``R``, ``t``, ``size``, ``scale``, ``category``, ``handle_visible``, ``frame_id``,
    ``instance_id``, ``score``) and ``model``. With ``detections`` (a folder of Mask R-CNN
    ``results_*.pkl``), crops come from the predicted masks; each takes the pose of the
    same-class ground-truth instance its mask overlaps most (IoU > 0.1), else ``instance_id``
    −1 with an identity pose and zero size. ``intrinsics`` replaces the kind's camera.
    """
    intr = KINDS[kind][1] if intrinsics is None else intrinsics
    depth, mask, label = _read_frame(prefix)
    frame = _Frame(depth, mask, label, intr, frame_id(prefix, kind), mug_meta)
    if detections is None:
        return _label_crops(frame, min_points, min_pixels)
    return _detection_crops(frame, prefix, detections, min_points)


# -- crop sets and their cache --------------------------------------------------------------
@dataclass
class CropSet:
    """Cropped object clouds of one split, concatenated.

    Attributes:
        points: ``(P, 3)`` float32, every crop's (sub-sampled) cloud one after the other.
        offsets: ``(n + 1,)`` int64, crop ``i`` is ``points[offsets[i]:offsets[i+1]]``.
        fields: per-crop arrays ``R (n,3,3)``, ``t``, ``size``, ``scale``, ``category``,
            ``handle_visible``, ``instance_id``, ``score``, ``frame_id`` (str), ``model`` (str).
        skipped: Instances dropped for fewer than ``min_points`` points.
        frames: Frames read.
    """

    points: np.ndarray
    offsets: np.ndarray
    fields: dict[str, np.ndarray]
    skipped: int
    frames: int

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def cloud(self, i: int) -> np.ndarray:
        """The stored ``(n_i, 3)`` cloud of crop ``i``."""
        return self.points[self.offsets[i]: self.offsets[i + 1]]

    def summary(self, name: str) -> str:
        """One line: objects, frames read and instances skipped, prefixed by ``name``."""
        return (f"{name}: {len(self)} objects from {self.frames} frames; skipped {self.skipped} "
                f"instances with fewer than the minimum number of points")


#: Frame files whose bytes go into the cache key (small: a few kB each).
HASHED_SUFFIXES = ("_label.json", "_label.pkl", "_meta.txt")
#: Frame files that enter the cache key by modification time and size only (images).
STAT_SUFFIXES = ("_depth.png", "_mask.png")


def _read_small(path: str) -> tuple[os.stat_result, bytes]:
    """``stat`` and bytes of a small file (``os.open`` costs far less than ``open`` per file)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        st, chunks = os.fstat(fd), []
        while chunk := os.read(fd, max(st.st_size, 1 << 16)):
            chunks.append(chunk)
        return st, b"".join(chunks)
    finally:
        os.close(fd)


def _add_file(h: Any, path: str, content: bool, name: str) -> None:
    try:
        st, data = _read_small(path) if content else (os.stat(path), b"")
    except OSError:
        h.update(f"{name}\0missing\n".encode())
        return
    h.update(f"{name}\0{st.st_mtime_ns}\0{st.st_size}\n".encode())
    h.update(data)


def files_fingerprint(hashed: Iterable[str | Path], stat_only: Iterable[str | Path] = (),
                      base: str | Path | None = None) -> str:
    """A digest of files: name, ``st_mtime_ns`` and ``st_size`` of each, plus the bytes of
    ``hashed`` (so that a same-size edit whose mtime was restored still changes it).

    Names are taken relative to ``base`` (a string prefix) when given, so that the digest
    does not depend on how the folder was named (relative or absolute).
    """
    h = hashlib.blake2b(digest_size=16)
    prefix = str(base) if base is not None else None
    for group, content in ((hashed, True), (stat_only, False)):
        h.update(b"\0group\0")
        for p in map(str, group):
            _add_file(h, p, content, p[len(prefix):] if prefix and p.startswith(prefix) else p)
    return h.hexdigest()


def settings_hash(split_dir: Path, frames: list[Path], settings: dict,
                  hashed: tuple[str, ...] = HASHED_SUFFIXES,
                  stat_only: tuple[str, ...] = STAT_SUFFIXES) -> str:
    """The cache key of a split's crops: its folder, ``settings`` and the fingerprint
    (:func:`files_fingerprint`) of every frame's files, ``prefix + suffix``."""
    files = files_fingerprint([f"{p}{s}" for p in frames for s in hashed],
                              [f"{p}{s}" for p in frames for s in stat_only], base=split_dir)
    key = json.dumps({"dir": str(split_dir.resolve()), "frames": len(frames), "files": files,
                      "version": CACHE_VERSION, **settings}, sort_keys=True, default=str)
    return hashlib.sha1(key.encode()).hexdigest()[:16]


def _cache_file(split_dir: Path, frames: list[Path], settings: dict, cache_dir: str | Path) -> Path:
    """The cache file of a split's crops; the key covers the mug meta and detection files too."""
    extra = {"mug_meta_files": files_fingerprint([settings["mug_meta"]] if settings["mug_meta"] else [])}
    if settings["detections"]:
        # stat only: a results_*.pkl holds the full-frame masks (MBs per frame)
        extra["detection_files"] = files_fingerprint(
            [], sorted(Path(settings["detections"]).glob("results_*.pkl")))
    tag = f"{split_dir.parent.name}_{split_dir.name}"
    return Path(cache_dir) / f"crops_{tag}_{settings_hash(split_dir, frames, {**settings, **extra})}.npz"


def cached_cropset(cache_file: Path, split_dir: Path, verbose: bool) -> CropSet | None:
    """The crop set in ``cache_file``, or None when there is none or it is corrupt."""
    if not cache_file.exists():
        return None
    try:
        cs = load_cropset(cache_file)
    except Exception:
        return None  # a corrupt cache is rebuilt
    if verbose or cs.skipped:
        print(f"[rfmpose.data] {cs.summary(str(split_dir))} (cache {cache_file.name})", file=sys.stderr)
    return cs


def _crop_frames(frames: list[Path], name: str, kind: str, min_points: int, cache_points: int,
                 detections: str | Path | None, mug_meta: dict | None, rng: np.random.Generator,
                 progress: bool) -> tuple[list[np.ndarray], dict[str, list], int]:
    """Every frame's crops: clouds sub-sampled to ``cache_points``, per-field lists, skipped count."""
    clouds, fields, skipped = [], {k: [] for k in (*FIELD_KEYS, *BOX_KEYS, "frame_id", "model")}, 0
    from rfmpose.progress import progress_bar

    for prefix in progress_bar(frames, f"cropping {name}", "frame", enabled=progress):
        crops, sk = crop_frame(prefix, kind, min_points, Path(detections) if detections else None, mug_meta)
        skipped += sk
        add_crops(crops, clouds, fields, cache_points, rng)
    return clouds, fields, skipped


def add_crops(crops: list[dict[str, Any]], clouds: list[np.ndarray], fields: dict[str, list], cache_points: int,
              rng: np.random.Generator) -> None:
    """Append crops to ``clouds`` (each a uniform subset of at most ``cache_points`` points, in
    their original order) and their ``fields``."""
    for c in crops:
        pts = c["points"]
        if len(pts) > cache_points:
            pts = pts[np.sort(rng.choice(len(pts), cache_points, replace=False))]
        clouds.append(pts)
        for k in fields:
            fields[k].append(c[k])


def stack_crops(clouds: list[np.ndarray], fields: dict[str, list], skipped: int, frames: int) -> CropSet:
    """The :class:`CropSet` of crops appended by :func:`add_crops` (empty arrays of the right shapes
    for none)."""
    offsets = np.zeros(len(clouds) + 1, np.int64)
    offsets[1:] = np.cumsum([len(c) for c in clouds])
    cs = CropSet(
        np.concatenate(clouds) if clouds else np.zeros((0, 3), np.float32), offsets,
        {k: np.asarray(v) for k, v in fields.items()}, skipped, frames,
    )
    if not clouds:
        for k, shape in (("R", (0, 3, 3)), ("t", (0, 3)), ("size", (0, 3))):
            cs.fields[k] = np.zeros(shape, np.float32)
        for k in BOX_KEYS:
            cs.fields[k] = np.zeros((0, 4), np.int32)
    return cs


def build_cropset(
    split_dir: str | Path,
    kind: str | None = None,
    min_points: int = MIN_POINTS,
    cache_points: int = 2048,
    detections: str | Path | None = None,
    mug_meta: str | Path | None = None,
    cache_dir: str | Path | None = None,
    seed: int = 0,
    progress: bool = True,
    verbose: bool = True,
) -> CropSet:
    """Crop every instance of a split folder, from the cache when the settings match.

    Clouds are stored sub-sampled to at most ``cache_points`` points (a uniform random subset,
    so sampling ``num_points ≤ cache_points`` from it is still a uniform sample of the crop).

    Args:
        split_dir: The split folder (``<root>/Real/test``, a synthetic world's ``train``, ...).
        kind: ``real``, ``camera`` or ``synth``; detected from the path when None.
        min_points: Instances with fewer points are skipped (and counted).
        cache_points: Points kept per crop in the cache.
        detections: Folder of Mask R-CNN ``results_*.pkl`` to crop with instead of GT masks.
        mug_meta: SPD's ``mug_meta.pkl``, to move mug origins back to the bbox centre.
        cache_dir: Where the ``.npz`` goes; None = no cache.
        seed: Seed of the cache sub-sampling.
        progress: Report progress while cropping (:mod:`rfmpose.progress`).
        verbose: Print the summary line (always done when instances were skipped).
    """
    split_dir = Path(split_dir)
    kind = kind or detect_kind(split_dir)
    if kind not in KINDS:
        raise UserError(f"unknown data kind {kind!r}; expected one of {', '.join(KINDS)}")
    frames = list_frames(split_dir)
    if not frames:
        raise UserError(f"no frames (*/NNNN_meta.txt) found in {split_dir}")
    settings = {"kind": kind, "min_points": min_points, "cache_points": cache_points,
                "detections": str(detections) if detections else None,
                "mug_meta": str(mug_meta) if mug_meta else None, "seed": seed}
    cache_file = None
    if cache_dir is not None:
        cache_file = _cache_file(split_dir, frames, settings, cache_dir)
        cs = cached_cropset(cache_file, split_dir, verbose)
        if cs is not None:
            return cs
    rng = np.random.default_rng(seed)
    parts = _crop_frames(frames, split_dir.name, kind, min_points, cache_points, detections,
                         load_mug_meta(mug_meta), rng, progress)
    cs = stack_crops(*parts, len(frames))
    print(f"[rfmpose.data] {cs.summary(str(split_dir))}", file=sys.stderr)
    if cache_file is not None:
        save_cropset(cs, cache_file)
    return cs


def save_cropset(cs: CropSet, path: Path) -> None:
    """Write a crop set to ``path`` atomically."""
    from rfmpose.fileio import atomic_write

    with atomic_write(path, "wb") as fh:
        np.savez(fh, points=cs.points, offsets=cs.offsets, skipped=cs.skipped, frames=cs.frames,
                 **{f"f_{k}": v for k, v in cs.fields.items()})


def load_cropset(path: str | Path) -> CropSet:
    """Read a crop set written by :func:`save_cropset`."""
    with np.load(path, allow_pickle=False) as z:
        fields = {k[2:]: z[k] for k in z.files if k.startswith("f_")}
        return CropSet(z["points"], z["offsets"], fields, int(z["skipped"]), int(z["frames"]))
