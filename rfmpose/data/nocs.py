"""Reader of the SPD-processed NOCS layout: CAMERA25, REAL275 and rfmpose's synthetic world.

One reader serves all three. A *split folder* holds scene folders of frames
``SCENE/NNNN_{depth,mask,meta,label}``: ``<root>/Real/test``, ``<root>/CAMERA/val`` or a
synthetic world's ``<root>/test``. For each frame and each labelled instance the object cloud is
the back-projection of the mask ∧ depth > 0 pixels; instances with fewer than ``min_points``
points are skipped and counted in a summary line. Cropped clouds are cached per split in one
``.npz`` keyed by a hash of the reader settings, so training never re-reads images.

Object samples follow ``docs/developer/contracts.md``.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import pickle
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from rfmpose.categories import CATEGORIES
from rfmpose.errors import UserError

#: Bump when the cache layout or crop semantics change.
CACHE_VERSION = 1
MIN_POINTS = 50
MUG_CLASS_ID = CATEGORIES.index("mug") + 1


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a ``width × height`` image."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 640
    height: int = 480

    def matrix(self) -> np.ndarray:
        """The ``(3, 3)`` camera matrix ``K``."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


REAL_INTRINSICS = Intrinsics(591.0125, 590.16775, 322.525, 244.11084)
CAMERA_INTRINSICS = Intrinsics(577.5, 577.5, 319.5, 239.5)

#: Source kinds: the first path part of their frame ids and their intrinsics.
KINDS = {"real": ("Real", REAL_INTRINSICS), "camera": ("CAMERA", CAMERA_INTRINSICS),
         "synth": ("synth", REAL_INTRINSICS)}


def detect_kind(split_dir: str | Path) -> str:
    """``camera`` under a ``CAMERA`` folder, ``synth`` inside a world with ``world.json``,
    ``real`` otherwise."""
    path = Path(split_dir).resolve()
    if "CAMERA" in path.parts:
        return "camera"
    if (path.parent / "world.json").exists() or (path.parent.parent / "world.json").exists():
        return "synth"
    return "real"


# -- file readers ---------------------------------------------------------------------------
def _open_image(path: Path) -> np.ndarray:
    from PIL import Image

    if not path.exists():
        raise UserError(f"missing file {path}")
    try:
        with Image.open(path) as img:
            return np.array(img)
    except Exception as exc:  # PIL raises several types for truncated or non-image files
        raise UserError(f"cannot read image {path}: {type(exc).__name__}: {exc}") from None


def read_depth(path: str | Path, strict: bool = False) -> np.ndarray:
    """Depth in millimetres, ``(H, W)`` uint16.

    A 3-channel CAMERA25 depth PNG encodes ``ch1·256 + ch2`` in OpenCV's BGR order (green·256 +
    red in RGB), with 32001 meaning no measurement (→ 0).

    Args:
        path: The image.
        strict: Also refuse what is almost surely not a depth map although it decodes as one:
            an 8-bit image (at most 255 mm) and a 3-channel image whose blue channel, unused by
            the CAMERA25 encoding, is not empty (a colour photo). ``rfmpose predict`` reads the
            user's ``--depth`` so.

    Raises:
        UserError: Missing or unreadable, a channel count other than 1 or 3, a non-integer
            dtype, values outside 0..65535, or (strict) an 8-bit or colour image.
    """
    arr = _open_image(Path(path))
    expected = "expected a single-channel 16-bit PNG in millimetres (or CAMERA25's 3-channel encoding)"
    if arr.ndim == 3:
        if arr.shape[2] != 3:
            raise UserError(f"depth image {path} has {arr.shape[2]} channels; {expected}")
        if strict and arr[..., 2].any():
            raise UserError(f"depth image {path} is a colour image (its blue channel, unused by depth "
                            f"encodings, is not empty); {expected}")
        depth = arr[..., 1].astype(np.uint32) * 256 + arr[..., 0].astype(np.uint32)
        depth[depth == 32001] = 0
        return depth.astype(np.uint16)
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.uint8, np.int16):
        raise UserError(f"depth image {path} has dtype {arr.dtype} and shape {arr.shape}; {expected}")
    if strict and arr.dtype == np.uint8:
        raise UserError(f"depth image {path} is 8-bit (at most 255 mm), likely a visualisation; {expected}")
    if arr.size and arr.dtype in (np.int32, np.int16) and (arr.min() < 0 or arr.max() > 65535):
        raise UserError(f"depth image {path} holds values from {arr.min()} to {arr.max()}; "
                        f"expected millimetres in 0..65535")
    return arr.astype(np.uint16)


def read_mask(path: str | Path) -> np.ndarray:
    """Instance mask ``(H, W)`` uint8 (255 = background); the third channel (BGR) of a
    3-channel mask, as the SPD code reads it.

    Raises:
        UserError: Missing or unreadable, not one, three or four channels, or values that are
            not 8-bit instance ids.
    """
    arr = _open_image(Path(path))
    if arr.ndim == 3:
        if arr.shape[2] not in (3, 4):
            raise UserError(f"mask image {path} has {arr.shape[2]} channels; expected a single-channel "
                            f"8-bit instance mask (255 = background)")
        arr = arr[..., 0]  # BGR channel 2 is the red channel
    if arr.ndim != 2 or arr.dtype.kind not in "biu":
        raise UserError(f"mask image {path} has dtype {arr.dtype} and shape {arr.shape}; expected a "
                        f"single-channel 8-bit instance mask (255 = background)")
    if arr.size and arr.dtype.kind != "b" and (arr.min() < 0 or arr.max() > 255):
        raise UserError(f"mask image {path} holds values up to {arr.max()}; expected 8-bit instance ids "
                        f"(255 = background)")
    return arr.astype(np.uint8)


def read_meta(path: str | Path) -> list[tuple[int, int, str]]:
    """``(inst_id, class_id, model_name)`` per line; CAMERA's ``synset model_id`` columns are
    joined as ``synset_model_id``."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"missing file {path}")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (3, 4):
            raise UserError(f"{path}:{n}: expected 'inst_id class_id model_name', got {line!r}")
        try:
            out.append((int(parts[0]), int(parts[1]), "_".join(parts[2:])))
        except ValueError:
            raise UserError(f"{path}:{n}: inst_id and class_id must be integers, got {line!r}") from None
    return out


LABEL_KEYS = ("class_ids", "instance_ids", "model_list", "size", "scales", "rotations", "translations")

#: Per-instance shape of each numeric label entry.
_LABEL_SHAPES = {"size": (3,), "scales": (), "rotations": (3, 3), "translations": (3,)}


def _label_numbers(path: Path, label: dict, key: str, n: int) -> np.ndarray:
    shape = (n, *_LABEL_SHAPES[key])
    try:
        arr = np.asarray(label[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"label file {path}: {key} is not numeric; expected an array of shape {shape}") from None
    if n == 0 and arr.size == 0:
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise UserError(f"label file {path}: {key} has shape {arr.shape}; expected {shape} "
                        f"({n} instances)")
    bad = ~np.isfinite(arr.reshape(n, -1)).all(axis=1)
    if bad.any():
        raise UserError(f"label file {path}: {key} of instance {int(np.argmax(bad))} is NaN or Inf")
    return arr


def _label_ints(path: Path, label: dict, key: str) -> np.ndarray:
    try:
        arr = np.asarray(label[key])
        ok = arr.ndim == 1 and (arr.dtype.kind in "iu" or (arr.dtype.kind == "f" and bool(np.all(arr == np.round(arr)))))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise UserError(f"label file {path}: {key} is {label[key]!r:.80}; expected a list of integers")
    return arr.astype(np.int64)


def read_label(path: str | Path) -> dict[str, Any]:
    """An SPD ``_label.pkl``: a dict with one entry per instance in every key of
    :data:`LABEL_KEYS` (and ``handle_visibility``, default all visible).

    The pickle is only read from a file the user pointed the reader at (a split folder of
    ``data.root``). The numeric entries come back as arrays: ``instance_ids`` and ``class_ids``
    ``(n,)`` int64, ``size`` ``(n, 3)``, ``scales`` ``(n,)``, ``rotations`` ``(n, 3, 3)``,
    ``translations`` ``(n, 3)`` float64.

    Raises:
        UserError: Missing, unreadable, not a dict, a missing key, entries of different
            lengths, wrong shapes or types, NaN/Inf, a non-positive scale, or a class id
            outside the NOCS classes 1..6.
    """
    path = Path(path)
    if not path.exists():
        raise UserError(f"missing file {path}")
    try:
        with open(path, "rb") as f:
            label = pickle.load(f)
    except Exception as exc:
        raise UserError(f"cannot read label file {path}: {type(exc).__name__}: {exc}") from None
    if not isinstance(label, dict) or any(k not in label for k in LABEL_KEYS):
        missing = [k for k in LABEL_KEYS if not isinstance(label, dict) or k not in label]
        raise UserError(f"label file {path} lacks keys {', '.join(missing)}")
    label = dict(label)
    instance_ids = _label_ints(path, label, "instance_ids")
    n = len(instance_ids)
    label.setdefault("handle_visibility", [1] * n)
    for key in (*LABEL_KEYS, "handle_visibility"):
        try:
            count = len(label[key])
        except TypeError:
            count = None
        if count != n:
            raise UserError(f"label file {path}: {key} has {'no length' if count is None else f'{count} entries'} "
                            f"but instance_ids has {n}")
    label["instance_ids"] = instance_ids
    classes = _label_ints(path, label, "class_ids")
    wrong = (classes < 1) | (classes > len(CATEGORIES))
    if wrong.any():
        j = int(np.argmax(wrong))
        names = ", ".join(f"{i + 1}={c}" for i, c in enumerate(CATEGORIES))
        raise UserError(f"label file {path}: class_ids[{j}]={classes[j]} is not a NOCS class; expected {names}")
    label["class_ids"] = classes
    for key in _LABEL_SHAPES:
        label[key] = _label_numbers(path, label, key, n)
    if (label["scales"] <= 0).any():
        j = int(np.argmax(label["scales"] <= 0))
        raise UserError(f"label file {path}: scales[{j}]={label['scales'][j]}; expected a positive scale")
    return label


# -- geometry -------------------------------------------------------------------------------
def backproject(depth_mm: np.ndarray, select: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Camera-frame points ``(M, 3)`` float32 (metres) of the selected pixels with depth > 0."""
    v, u = np.nonzero(select & (depth_mm > 0))
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    x = (u - intr.cx) * z / intr.fx
    y = (v - intr.cy) * z / intr.fy
    return np.stack([x, y, z], 1).astype(np.float32)


def sample_points(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of ``points``: without replacement when there are enough, with otherwise."""
    idx = rng.choice(len(points), n, replace=len(points) < n)
    return points[idx]


# -- frames -----------------------------------------------------------------------------------
def list_frames(split_dir: str | Path) -> list[Path]:
    """Sorted frame prefixes (``SCENE/NNNN``) of a split folder, from its ``_meta.txt`` files."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise UserError(f"data folder {split_dir} does not exist; expected scene folders of "
                        "NNNN_{depth,mask,meta,label} files")
    metas = sorted(glob.glob(str(split_dir / "*" / "*_meta.txt")))
    return [Path(m[: -len("_meta.txt")]) for m in metas]


def frame_id(prefix: Path, kind: str) -> str:
    """``Real/test/scene_1/0000``-style id of a frame prefix."""
    return f"{KINDS[kind][0]}/{prefix.parent.parent.name}/{prefix.parent.name}/{prefix.name}"


def load_mug_meta(path: str | Path | None) -> dict | None:
    """SPD's ``mug_meta.pkl`` (model name → (T0 (3,), s0)), or None.

    Raises:
        UserError: Missing, unreadable, or not a dict of ``(T0, s0)`` pairs.
    """
    if path is None:
        return None
    path = Path(path)
    if not path.exists():
        raise UserError(f"missing file {path} (SPD's obj_models/mug_meta.pkl)")
    try:
        with open(path, "rb") as f:
            meta = pickle.load(f)
    except Exception as exc:
        raise UserError(f"cannot read mug meta file {path}: {type(exc).__name__}: {exc}") from None
    if not isinstance(meta, dict):
        raise UserError(f"mug meta file {path} holds a {type(meta).__name__}; expected a dict of "
                        f"model name -> (T0, s0)")
    out = {}
    for model, value in meta.items():
        try:
            T0, s0 = np.asarray(value[0], np.float64).reshape(3), float(value[1])
            ok = bool(np.isfinite(T0).all()) and np.isfinite(s0) and s0 > 0
        except (TypeError, ValueError, IndexError, KeyError):
            ok = False
        if not ok:
            raise UserError(f"mug meta file {path}: entry {model!r} is {value!r:.80}; expected (T0 (3,), s0 > 0)")
        out[model] = (T0, s0)
    return out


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


def read_detections(path: Path, image_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Mask R-CNN ``results_*.pkl`` (SPD's layout): masks ``(H, W, N)`` bool, class ids
    ``(N,)`` int64 in 1..6, scores ``(N,)`` float64.

    The pickle is only read from the detections folder the user named (``data.detections``).

    Raises:
        UserError: Unreadable, missing keys, masks not the size of the frame, counts that
            disagree, class ids outside 1..6, or NaN scores.
    """
    expected = "expected a dict with pred_masks (H, W, N), pred_class_ids (N,), pred_scores (N,)"
    try:
        with open(path, "rb") as f:
            det = pickle.load(f)
        masks = np.asarray(det["pred_masks"])
        classes, scores = np.asarray(det["pred_class_ids"]), np.asarray(det["pred_scores"])
    except Exception as exc:
        raise UserError(f"cannot read detection file {path} ({expected}): {type(exc).__name__}: {exc}") from None
    if masks.ndim == 2:
        masks = masks[..., None]
    if masks.ndim != 3 or masks.shape[:2] != tuple(image_shape):
        raise UserError(f"detection file {path}: pred_masks has shape {masks.shape}; expected "
                        f"({image_shape[0]}, {image_shape[1]}, N), the frame's size")
    n = masks.shape[-1]
    for name, arr in (("pred_class_ids", classes), ("pred_scores", scores)):
        if arr.shape != (n,) or arr.dtype.kind not in "biuf":
            raise UserError(f"detection file {path}: {name} has shape {arr.shape} and dtype {arr.dtype}; "
                            f"expected ({n},) numbers, one per mask")
    if not np.isfinite(scores).all():
        raise UserError(f"detection file {path}: pred_scores holds NaN or Inf")
    wrong = (classes < 1) | (classes > len(CATEGORIES)) | (classes != np.round(classes))
    if wrong.any():
        j = int(np.argmax(wrong))
        raise UserError(f"detection file {path}: pred_class_ids[{j}]={classes[j]} is not a NOCS class id 1..6")
    return masks.astype(bool), classes.astype(np.int64), scores.astype(np.float64)


def _find_detection(det_dir: Path, prefix: Path) -> Path | None:
    hits = sorted(det_dir.glob(f"results_*{prefix.parent.name}_{prefix.name}.pkl"))
    return hits[0] if hits else None


def crop_frame(
    prefix: Path,
    kind: str,
    min_points: int = MIN_POINTS,
    detections: Path | None = None,
    mug_meta: dict | None = None,
    min_pixels: int = 0,
) -> tuple[list[dict[str, Any]], int]:
    """Object crops of one frame and the number of instances skipped for too few points.

    Each crop holds the full cloud ``points (M, 3)`` plus the sample fields of the contract
    (``R``, ``t``, ``size``, ``scale``, ``category``, ``handle_visible``, ``frame_id``,
    ``instance_id``, ``score``) and ``model``. With ``detections`` (a folder of Mask R-CNN
    ``results_*.pkl``), crops come from the predicted masks; each takes the pose of the
    same-class ground-truth instance its mask overlaps most (IoU > 0.1), else ``instance_id``
    −1 with an identity pose and zero size.
    """
    intr = KINDS[kind][1]
    depth = read_depth(f"{prefix}_depth.png")
    mask = read_mask(f"{prefix}_mask.png")
    if depth.shape != mask.shape:
        raise UserError(f"{prefix}_depth.png is {depth.shape} but {prefix}_mask.png is {mask.shape}")
    label = read_label(f"{prefix}_label.pkl")
    fid = frame_id(prefix, kind)
    crops, skipped = [], 0

    def make(points, j, score, inst_id):
        if j is None:
            R, t, s, nocs = np.eye(3), np.zeros(3), 0.0, np.zeros(3)
            cls, handle, model = det_cls, True, ""
        else:
            R, t, s, nocs = _instance_pose(label, j, mug_meta)
            cls = int(label["class_ids"][j])
            handle = bool(label["handle_visibility"][j]) if cls == MUG_CLASS_ID else True
            model = str(label["model_list"][j])
        return {
            "points": points, "R": R.astype(np.float32), "t": t.astype(np.float32),
            "size": (nocs * s).astype(np.float32), "scale": np.float32(s),
            "category": np.int64(cls - 1), "handle_visible": bool(handle), "frame_id": fid,
            "instance_id": np.int64(inst_id), "score": np.float32(score), "model": model,
        }

    if detections is None:
        for j, inst in enumerate(label["instance_ids"]):
            sel = mask == int(inst)
            if min_pixels and sel.sum() < min_pixels:
                continue
            pts = backproject(depth, sel, intr)
            if len(pts) < min_points:
                skipped += 1
                continue
            crops.append(make(pts, j, 1.0, int(inst)))
        return crops, skipped

    det_path = _find_detection(Path(detections), prefix)
    if det_path is None:
        raise UserError(f"no detection file results_*{prefix.parent.name}_{prefix.name}.pkl "
                        f"in {detections} for frame {prefix}")
    masks, det_classes, scores = read_detections(det_path, depth.shape)
    for d in range(masks.shape[-1]):
        det_cls = int(det_classes[d])
        m = masks[..., d]
        pts = backproject(depth, m, intr)
        if len(pts) < min_points:
            skipped += 1
            continue
        best, best_iou = None, 0.1
        for j, inst in enumerate(label["instance_ids"]):
            if int(label["class_ids"][j]) != det_cls:
                continue
            g = mask == int(inst)
            iou = (g & m).sum() / max((g | m).sum(), 1)
            if iou > best_iou:
                best, best_iou = j, iou
        inst_id = int(label["instance_ids"][best]) if best is not None else -1
        crops.append(make(pts, best, float(scores[d]), inst_id))
    return crops, skipped


# -- crop sets and cache ----------------------------------------------------------------------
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


FIELD_KEYS = ("R", "t", "size", "scale", "category", "handle_visible", "instance_id", "score")


def _settings_hash(split_dir: Path, frames: list[Path], settings: dict) -> str:
    stat = 0
    for p in frames:
        try:
            stat += os.stat(f"{p}_label.pkl").st_size + os.stat(f"{p}_depth.png").st_size
        except OSError:
            pass
    key = json.dumps({"dir": str(split_dir.resolve()), "frames": len(frames), "bytes": stat,
                      "version": CACHE_VERSION, **settings}, sort_keys=True, default=str)
    return hashlib.sha1(key.encode()).hexdigest()[:16]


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
        progress: Show a tqdm bar while cropping.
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
        tag = f"{split_dir.parent.name}_{split_dir.name}"
        cache_file = Path(cache_dir) / f"crops_{tag}_{_settings_hash(split_dir, frames, settings)}.npz"
        if cache_file.exists():
            try:
                cs = load_cropset(cache_file)
            except Exception:
                cs = None  # a corrupt cache is rebuilt
            if cs is not None:
                if verbose or cs.skipped:
                    print(f"[rfmpose.data] {cs.summary(str(split_dir))} (cache {cache_file.name})",
                          file=sys.stderr)
                return cs
    rng = np.random.default_rng(seed)
    mm = load_mug_meta(mug_meta)
    clouds, fields, skipped = [], {k: [] for k in (*FIELD_KEYS, "frame_id", "model")}, 0
    it: Iterable[Path] = frames
    if progress:
        from tqdm import tqdm

        it = tqdm(frames, desc=f"cropping {split_dir.name}", unit="frame", leave=False,
                  disable=None)
    for prefix in it:
        crops, sk = crop_frame(prefix, kind, min_points, Path(detections) if detections else None, mm)
        skipped += sk
        for c in crops:
            pts = c["points"]
            if len(pts) > cache_points:
                pts = pts[np.sort(rng.choice(len(pts), cache_points, replace=False))]
            clouds.append(pts)
            for k in fields:
                fields[k].append(c[k])
    offsets = np.zeros(len(clouds) + 1, np.int64)
    offsets[1:] = np.cumsum([len(c) for c in clouds])
    cs = CropSet(
        np.concatenate(clouds) if clouds else np.zeros((0, 3), np.float32), offsets,
        {k: np.asarray(v) for k, v in fields.items()}, skipped, len(frames),
    )
    if not clouds:
        for k, shape in (("R", (0, 3, 3)), ("t", (0, 3)), ("size", (0, 3))):
            cs.fields[k] = np.zeros(shape, np.float32)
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


def to_sample(crop: dict[str, Any], points: np.ndarray) -> dict[str, Any]:
    """The contract's object-sample dict (torch tensors) from crop fields and sampled points."""
    import torch

    return {
        "points": torch.as_tensor(np.ascontiguousarray(points, np.float32)),
        "R": torch.as_tensor(np.asarray(crop["R"], np.float32)),
        "t": torch.as_tensor(np.asarray(crop["t"], np.float32)),
        "size": torch.as_tensor(np.asarray(crop["size"], np.float32)),
        "scale": torch.tensor(float(crop["scale"]), dtype=torch.float32),
        "category": torch.tensor(int(crop["category"]), dtype=torch.int64),
        "handle_visible": torch.tensor(bool(crop["handle_visible"])),
        "frame_id": str(crop["frame_id"]),
        "instance_id": torch.tensor(int(crop["instance_id"]), dtype=torch.int64),
        "score": torch.tensor(float(crop["score"]), dtype=torch.float32),
    }


class ObjectDataset:
    """A torch ``Dataset`` of object samples over a :class:`CropSet`.

    Args:
        crops: The crop set.
        num_points: Points per sample.
        augment (Callable | None): A callable on sample dicts (training only), or None.
        train: Random point sampling each access when True; a fixed sample per index otherwise.
        seed: Seed of the evaluation sampling.
    """

    def __init__(self, crops: CropSet, num_points: int = 1024, augment=None, train: bool = False,
                 seed: int = 0) -> None:
        self.crops, self.num_points, self.augment = crops, int(num_points), augment
        self.train, self.seed = train, seed

    def __len__(self) -> int:
        return len(self.crops)

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        if self.train:
            rng = np.random.default_rng(int(torch.randint(0, 2**62, ()).item()))
        else:
            rng = np.random.default_rng([self.seed, i])
        f = self.crops.fields
        crop = {k: f[k][i] for k in (*FIELD_KEYS, "frame_id")}
        sample = to_sample(crop, sample_points(self.crops.cloud(i), self.num_points, rng))
        for k in f:  # reader-specific extras (e.g. Omni6DPose symmetry labels) pass through
            if k not in FIELD_KEYS and k not in ("frame_id", "model"):
                sample[k] = str(f[k][i])
        if self.augment is not None and self.train:
            sample = self.augment(sample)
        return sample
