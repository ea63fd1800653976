"""Reader of Omni6DPose frames (ROPE real test, SOPE simulated train).

Layout: ``SPLIT/SCENE/FRAME_{meta.json, color.png, mask.exr, depth.exr}``. Depth is in metres
(values > 1000 are invalid); the mask id of a pixel is ``round(exr × 255)``. ``meta.json`` holds
per-frame intrinsics (``camera.intrinsics``) and ``objects`` keyed ``"<mask_id>_<name>"`` with
``quaternion_wxyz``, ``translation``, ``is_valid`` and ``meta{oid, class_name, class_label,
scale, bbox_side_len}``. Symmetry labels come from the object meta file
(``Meta/obj_meta.json``: ``instance_dict[oid].tag.symmetry``) when it exists and are passed
through as the ``symmetry`` string of each sample (e.g. ``"any=False x=none y=any z=none"``).

Only objects of the six NOCS categories become samples (the contract's ``category`` indexes
``CATEGORIES``); the others, invalid objects and crops with too few points are counted in the
summary line. EXR reading needs the optional ``OpenEXR`` package (``pip install OpenEXR``).
"""

from __future__ import annotations

import glob
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.categories import CATEGORIES
from rfmpose.data.camera import Intrinsics
from rfmpose.data.crops import (
    BOX_KEYS, FIELD_KEYS, MIN_POINTS, CropSet, add_crops, cached_cropset, files_fingerprint, mask_box, save_cropset,
    settings_hash, stack_crops,
)
from rfmpose.errors import UserError

EXR_PACKAGE = "OpenEXR"
#: Frame files of the crop cache key: content-hashed, and by modification time and size only.
OMNI_HASHED, OMNI_STAT = ("_meta.json",), ("_depth.exr", "_mask.exr")


def read_exr(path: str | Path) -> np.ndarray:
    """The first channel of an EXR image as ``(H, W)`` float32."""
    path = Path(path)
    try:
        import OpenEXR
    except ImportError:
        raise UserError(f"reading {path} needs the optional EXR package: "
                        f"pip install {EXR_PACKAGE}") from None
    if not path.exists():
        raise UserError(f"missing file {path}")
    try:
        with OpenEXR.File(str(path)) as f:
            channels = f.channels()
            for name in ("Y", "R", "RGB", "RGBA", "V", "Z"):
                if name in channels:
                    px = channels[name].pixels
                    break
            else:
                px = next(iter(channels.values())).pixels
    except Exception as exc:
        raise UserError(f"cannot read EXR file {path}: {type(exc).__name__}: {exc}") from None
    px = np.asarray(px, np.float32)
    return px[..., 0] if px.ndim == 3 else px


def write_exr(path: str | Path, image: np.ndarray) -> None:
    """Write a single-channel float32 EXR (channel ``R``); for fixtures and conversions."""
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"R": np.ascontiguousarray(image, np.float32)}).write(str(path))


def read_meta_json(path: str | Path) -> dict[str, Any]:
    """Read a frame's ``meta.json``; a missing file or one without ``camera.intrinsics`` and
    ``objects`` raises ``UserError`` naming its path."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"missing file {path}")
    try:
        meta = json.loads(path.read_bytes())  # bytes: a file that is not UTF-8 is a ValueError
        meta["camera"]["intrinsics"]
        meta["objects"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"corrupt Omni6DPose meta file {path}: expected JSON with "
                        f"camera.intrinsics and objects ({type(exc).__name__}: {exc})") from None
    return meta


def load_obj_meta(paths: str | Path | list | tuple | None) -> dict[str, Any]:
    """``instance_dict`` of one or more object meta files (``obj_meta.json``,
    ``real_obj_meta.json``), merged; files that do not exist are left out."""
    if paths is None:
        return {}
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out: dict[str, Any] = {}
    for path in paths:
        if not Path(path).exists():
            continue
        try:
            out.update(json.loads(Path(path).read_bytes()).get("instance_dict", {}))
        except (OSError, ValueError, AttributeError) as exc:
            raise UserError(f"corrupt object meta file {path}: {type(exc).__name__}: {exc}") from None
    return out


def symmetry_string(sym: dict[str, Any] | None) -> str:
    """``"any=False x=none y=any z=none"`` from a symmetry label dict ("unknown" when None)."""
    if not sym:
        return "unknown"
    return " ".join(f"{k}={sym.get(k, 'none')}" for k in ("any", "x", "y", "z"))


def _quat_wxyz_to_matrix(q) -> np.ndarray:
    """Rotation matrix of an Omni6DPose quaternion (w, x, y, z order)."""
    import torch

    from rfmpose.geometry.rotations import quat_to_matrix, quat_wxyz_to_xyzw

    return quat_to_matrix(quat_wxyz_to_xyzw(torch.as_tensor(q, dtype=torch.float64))).numpy()


def crop_omni_frame(prefix: Path, obj_meta: dict[str, Any], min_points: int = MIN_POINTS,
                    ) -> tuple[list[dict[str, Any]], dict[str, int]]:
    """Object crops of one frame and the counts of what was left out
    (``few_points``, ``invalid``, ``other_class``)."""
    meta = read_meta_json(f"{prefix}_meta.json")
    k = meta["camera"]["intrinsics"]
    intr = Intrinsics(float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"]),
                      int(k.get("width", 0)), int(k.get("height", 0)))
    depth = read_exr(f"{prefix}_depth.exr")
    mask = np.round(read_exr(f"{prefix}_mask.exr") * 255).astype(np.int64)
    if depth.shape != mask.shape:
        raise UserError(f"{prefix}_depth.exr is {depth.shape} but {prefix}_mask.exr is {mask.shape}")
    depth = np.where((depth > 0) & (depth <= 1000) & np.isfinite(depth), depth, 0.0)
    fid = f"Omni6DPose/{prefix.parent.parent.name}/{prefix.parent.name}/{prefix.name}"
    counts = {"few_points": 0, "invalid": 0, "other_class": 0}
    crops = []
    for key, obj in meta["objects"].items():
        om = obj.get("meta", {})
        name = str(om.get("class_name", ""))
        if name not in CATEGORIES:
            counts["other_class"] += 1
            continue
        if not obj.get("is_valid", True):
            counts["invalid"] += 1
            continue
        mask_id = int(obj.get("mask_id", str(key).split("_")[0]))
        v, u = np.nonzero((mask == mask_id) & (depth > 0))
        if len(v) < min_points:
            counts["few_points"] += 1
            continue
        z = depth[v, u].astype(np.float64)
        pts = np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], 1)
        box = mask_box(mask == mask_id)
        info = obj_meta.get(om.get("oid", ""), {})
        if info.get("dimensions") is not None:
            size = np.asarray(om["scale"], np.float64) * np.asarray(info["dimensions"], np.float64)
        else:
            size = np.asarray(om.get("bbox_side_len", [0, 0, 0]), np.float64)
        sym = info.get("tag", {}).get("symmetry") or om.get("symmetry")
        crops.append({
            "points": pts.astype(np.float32),
            "R": _quat_wxyz_to_matrix(obj["quaternion_wxyz"]).astype(np.float32),
            "t": np.asarray(obj["translation"], np.float32),
            "size": size.astype(np.float32), "scale": np.float32(np.linalg.norm(size)),
            "category": np.int64(CATEGORIES.index(name)), "handle_visible": True,
            "frame_id": fid, "instance_id": np.int64(mask_id), "score": np.float32(1.0),
            "model": str(om.get("oid", "")), "symmetry": symmetry_string(sym), "bbox": box, "gt_bbox": box,
        })
    return crops, counts


def build_omni_cropset(split_dir: str | Path, obj_meta: str | Path | list | None = None,
                       min_points: int = MIN_POINTS, cache_points: int = 2048,
                       cache_dir: str | Path | None = None, seed: int = 0,
                       progress: bool = True) -> CropSet:
    """Crop every valid NOCS-category object of an Omni6DPose split folder (cached)."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise UserError(f"Omni6DPose split folder {split_dir} does not exist")
    frames = [Path(m[: -len("_meta.json")]) for m in sorted(glob.glob(str(split_dir / "*" / "*_meta.json")))]
    if not frames:
        raise UserError(f"no frames (*/FRAME_meta.json) found in {split_dir}")
    metas = list(obj_meta) if isinstance(obj_meta, (list, tuple)) else [obj_meta]
    settings = {"reader": "omni6dpose", "min_points": min_points, "cache_points": cache_points,
                "obj_meta": [str(p) for p in metas], "seed": seed,
                "obj_meta_files": files_fingerprint([p for p in metas if p is not None])}
    cache_file = None
    if cache_dir is not None:
        h = settings_hash(split_dir, frames, settings, OMNI_HASHED, OMNI_STAT)
        cache_file = Path(cache_dir) / f"omni_{split_dir.name}_{h}.npz"
        cs = cached_cropset(cache_file, split_dir, True)
        if cs is not None:
            return cs
    om = load_obj_meta(obj_meta)
    rng = np.random.default_rng(seed)
    keys = (*FIELD_KEYS, *BOX_KEYS, "frame_id", "model", "symmetry")
    fields: dict[str, list] = {k: [] for k in keys}
    clouds, totals = [], {"few_points": 0, "invalid": 0, "other_class": 0}
    from rfmpose.progress import progress_bar

    for prefix in progress_bar(frames, f"cropping {split_dir.name}", "frame", enabled=progress):
        crops, counts = crop_omni_frame(prefix, om, min_points)
        for k in totals:
            totals[k] += counts[k]
        add_crops(crops, clouds, fields, cache_points, rng)
    cs = stack_crops(clouds, fields, totals["few_points"], len(frames))
    print(f"[rfmpose.data] {cs.summary(str(split_dir))}; left out {totals['invalid']} invalid "
          f"objects and {totals['other_class']} objects outside the NOCS categories", file=sys.stderr)
    if cache_file is not None:
        save_cropset(cs, cache_file)
    return cs
