"""Reader of BOP-layout scene folders (bop_toolkit's ``docs/bop_datasets_format.md``).

Layout: ``SPLIT/SCENE/scene_camera.json`` (per image id ``cam_K``, 9 numbers row-major, and
``depth_scale``: depth PNG value × depth_scale = mm), ``SCENE/scene_gt.json`` (per image id a list
of ``{cam_R_m2c, cam_t_m2c (mm), obj_id}``, the list index being the gt index),
``SCENE/depth/IMID.png`` and ``SCENE/mask_visib/IMID_GTIDX.png`` (255 inside); the model boxes
come from ``models_info.json`` (``min_x, min_y, min_z, size_x, size_y, size_z`` in mm).

BOP objects are instances, not categories: a user's object map (:func:`parse_object_map`) names
the category of each ``obj_id`` it covers and the rotation ``R`` from the model frame into the
category's NOCS frame (identity by default). Other objects are left out and counted. The ground
truth of a mapped instance, in the NOCS frame: ``R = R_m2c R_alignᵀ``, ``t = t_m2c + R_m2c c``
(``c`` the centre of the model box, metres) and ``size = |R_align| (size_x, size_y, size_z)``
(metres); ``scale = ‖size‖``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.categories import CATEGORIES
from rfmpose.data.camera import Intrinsics, backproject
from rfmpose.data.crops import (
    BOX_KEYS, FIELD_KEYS, MIN_POINTS, CropSet, add_crops, cached_cropset, files_fingerprint, mask_box, save_cropset,
    settings_hash, stack_crops,
)
from rfmpose.data.readers import one_line, read_depth, read_mask
from rfmpose.errors import UserError

SCENE_CAMERA, SCENE_GT, MODELS_INFO = "scene_camera.json", "scene_gt.json", "models_info.json"
#: Where the object map comes from in messages.
OBJECTS_SETTING = "data.objects"
MAP_EXAMPLE = "e.g. data.objects='{1: mug, 5: bowl}' or data.objects=objects.yaml"


# -- the object map ----------------------------------------------------------------------------
@dataclass(frozen=True)
class MappedObject:
    """A BOP object's category and the rotation ``align (3, 3)`` of its model coordinates into
    the category's NOCS canonical frame."""

    category: str
    align: np.ndarray


def parse_object_map(value: Any, source: str = OBJECTS_SETTING) -> dict[int, MappedObject]:
    """The object map of ``value``: ``{obj_id: category}`` or ``{obj_id: {category, R}}`` (``R``
    3×3, default identity), or the path of a JSON/YAML file holding one. A map already parsed is
    returned as it is.

    Raises:
        UserError: No map, an unreadable file, a key that is not an obj_id, a category outside
            :data:`~rfmpose.categories.CATEGORIES` or an ``R`` that is not a rotation.
    """
    from rfmpose.config import to_plain

    if isinstance(value, Mapping) and value and all(isinstance(v, MappedObject) for v in value.values()):
        return dict(value)
    value = to_plain(value)
    if value is None or value == "" or value == {}:
        raise UserError(f"{source} is not set: map the BOP obj_ids to categories, {MAP_EXAMPLE}")
    if isinstance(value, (str, Path)):
        source, value = str(value), _read_map_file(Path(str(value)).expanduser())
    if not isinstance(value, Mapping):
        raise UserError(f"{source}: expected a mapping of obj_id to a category or {{category, R}}, "
                        f"got {type(value).__name__} {value!r:.80}")
    return {_obj_id(key, source): _mapped_object(key, entry, source) for key, entry in value.items()}


def _read_map_file(path: Path) -> Any:
    """The content of an object-map file (``.json``, else YAML)."""
    if not path.is_file():
        raise UserError(f"object map file {path} does not exist; expected a JSON or YAML file of "
                        f"obj_id: category entries ({MAP_EXAMPLE})")
    try:
        text = path.read_text(encoding="utf-8")
        if path.suffix.lower() == ".json":
            return json.loads(text)
        import yaml

        return yaml.safe_load(text)
    except Exception as exc:  # OSError, UnicodeDecodeError, JSON and YAML errors
        raise UserError(f"cannot read object map file {path} ({one_line(exc)}); expected JSON or YAML "
                        f"obj_id: category entries") from None


def _obj_id(key: Any, source: str) -> int:
    text = str(key).strip()
    if not text.isdigit() or int(text) < 1:
        raise UserError(f"{source}: key {key!r} is not an obj_id; expected positive integers")
    return int(text)


def _mapped_object(key: Any, entry: Any, source: str) -> MappedObject:
    if isinstance(entry, str):
        category, rotation = entry, None
    elif isinstance(entry, Mapping) and "category" in entry and set(entry) <= {"category", "R"}:
        category, rotation = entry["category"], entry.get("R")
    else:
        raise UserError(f"{source}: obj_id {key}: expected a category name or {{category: NAME, R: 3x3}}, "
                        f"got {entry!r:.80}")
    if category not in CATEGORIES:
        raise UserError(f"{source}: obj_id {key} is mapped to {category!r}; expected one of "
                        f"{', '.join(CATEGORIES)}")
    return MappedObject(str(category), alignment(rotation, f"{source}: obj_id {key}"))


def alignment(rotation: Any, where: str) -> np.ndarray:
    """The ``(3, 3)`` rotation of an object-map entry's ``R`` (identity for None).

    Raises:
        UserError: Not 3 rows of 3 finite numbers, not orthonormal (to 1e-3) or a reflection.
    """
    if rotation is None:
        return np.eye(3)
    try:
        matrix = np.asarray(rotation, dtype=np.float64)
    except (TypeError, ValueError):
        matrix = np.zeros(0)
    ok = matrix.shape == (3, 3) and bool(np.isfinite(matrix).all())
    if ok:
        ok = np.allclose(matrix @ matrix.T, np.eye(3), atol=1e-3) and np.linalg.det(matrix) > 0
    if not ok:
        raise UserError(f"{where}: R={rotation!r:.120} is not a rotation; expected 3 rows of 3 numbers, "
                        f"orthonormal with determinant +1 (model frame -> NOCS frame)")
    return matrix


# -- files ---------------------------------------------------------------------------------
def read_json_mapping(path: Path, expected: str) -> dict[str, Any]:
    """A JSON file holding an object (mapping).

    Raises:
        UserError: Missing, unreadable, not JSON or not a mapping, naming ``path`` and ``expected``.
    """
    if not path.is_file():
        raise UserError(f"missing file {path}; expected {expected}")
    try:
        data = json.loads(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise UserError(f"cannot read {path} ({one_line(exc)}); expected {expected}") from None
    if not isinstance(data, dict):
        raise UserError(f"{path} holds a JSON {type(data).__name__}; expected {expected}")
    return data


def image_camera(scene_camera: Path, image_id: int, shape: tuple[int, ...],
                 cameras: dict[str, Any] | None = None) -> tuple[Intrinsics, float]:
    """The camera of image ``image_id`` (of a ``shape`` depth image) in ``scene_camera.json``
    and its depth scale (PNG value × scale = mm).

    Raises:
        UserError: The file does not list the image, or its ``cam_K`` / ``depth_scale`` is bad.
    """
    if cameras is None:
        cameras = read_json_mapping(scene_camera, "per image id {cam_K: 9 numbers, depth_scale}")
    entry = cameras.get(str(image_id))
    if entry is None:
        ids = sorted(int(k) for k in cameras if str(k).isdigit())
        listed = ", ".join(map(str, ids[:8])) + (", ..." if len(ids) > 8 else "")
        raise UserError(f"{scene_camera} has no entry for image id {image_id} (it lists {listed or 'none'})")
    try:
        K = np.asarray(entry["cam_K"], np.float64).reshape(3, 3)
        scale = float(entry.get("depth_scale", 1.0))
    except (KeyError, TypeError, ValueError, AttributeError):
        raise UserError(f"{scene_camera}: image {image_id}: expected cam_K (9 numbers, row-major) and "
                        f"depth_scale (a number)") from None
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0 and np.isfinite(scale) and scale > 0):
        raise UserError(f"{scene_camera}: image {image_id}: cam_K {K.reshape(-1).tolist()} and depth_scale "
                        f"{scale}; expected positive focal lengths, finite centres and a positive depth_scale")
    return Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], int(shape[1]), int(shape[0])), scale


def read_models_info(path: Path) -> dict[int, dict[str, Any]]:
    """``obj_id -> entry`` of a ``models_info.json``."""
    data = read_json_mapping(path, "per obj_id min_x, min_y, min_z, size_x, size_y, size_z in mm")
    return {int(k): v for k, v in data.items() if str(k).strip().isdigit()}


def model_box(models_info: dict[int, Any], path: Path, obj_id: int, obj: MappedObject) -> tuple[np.ndarray, np.ndarray]:
    """The centre ``(3,)`` and extents ``(3,)`` (metres, model frame) of object ``obj_id``'s box.

    Raises:
        UserError: No entry for it, or one without finite mins and positive sizes.
    """
    try:
        entry = models_info[obj_id]
        low = np.array([float(entry[f"min_{a}"]) for a in "xyz"])
        extents = np.array([float(entry[f"size_{a}"]) for a in "xyz"])
        ok = bool(np.isfinite(low).all() and np.isfinite(extents).all() and (extents > 0).all())
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise UserError(f"{path}: no valid entry for obj_id {obj_id} (mapped to {obj.category}); expected "
                        f"min_x, min_y, min_z, size_x, size_y, size_z in mm")
    return (low + extents / 2) / 1000.0, extents / 1000.0


def nocs_pose(R_m2c: np.ndarray, t_m2c_mm: np.ndarray, obj: MappedObject, centre: np.ndarray,
              extents: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R``, ``t`` (metres) and ``size`` (metres) of an instance in its category's NOCS frame."""
    R = R_m2c @ obj.align.T
    t = t_m2c_mm / 1000.0 + R_m2c @ centre
    return R, t, np.abs(obj.align) @ extents


def _gt_entry(entry: Any, path: Path, image_id: int, index: int) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """``(obj_id, R_m2c or None, t_m2c in mm or None)`` of one ``scene_gt.json`` entry."""
    try:
        obj_id = int(entry["obj_id"])
        if "cam_R_m2c" not in entry and "cam_t_m2c" not in entry:
            return obj_id, None, None
        R = np.asarray(entry["cam_R_m2c"], np.float64).reshape(3, 3)
        t = np.asarray(entry["cam_t_m2c"], np.float64).reshape(3)
        ok = bool(np.isfinite(R).all() and np.isfinite(t).all())
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise UserError(f"{path}: image {image_id}, gt {index}: expected obj_id (an integer), cam_R_m2c "
                        f"(9 numbers) and cam_t_m2c (3 numbers, mm)")
    return obj_id, R, t


# -- a scene -------------------------------------------------------------------------------
class BopScene:
    """One BOP scene folder: its images in image-id order, their cameras and the crops of the
    mapped objects in them.

    Args:
        scene_dir: The scene folder (``SPLIT/000001``).
        objects: The object map (:func:`parse_object_map`).
        models_info: The ``models_info.json``, read when the first ground truth needs it.
    """

    def __init__(self, scene_dir: str | Path, objects: dict[int, MappedObject], models_info: str | Path) -> None:
        self.scene_dir = Path(scene_dir)
        self.objects, self.models_info_path = objects, Path(models_info)
        self.camera_path, self.gt_path = self.scene_dir / SCENE_CAMERA, self.scene_dir / SCENE_GT
        self.cameras = read_json_mapping(self.camera_path, "per image id {cam_K: 9 numbers, depth_scale}")
        self.gt = read_json_mapping(self.gt_path, "per image id a list of {cam_R_m2c, cam_t_m2c, obj_id}")
        bad = [k for k in self.cameras if not str(k).strip().isdigit()]
        if bad:
            raise UserError(f"{self.camera_path}: key {bad[0]!r} is not an image id; expected integers")
        self.image_ids = sorted(int(k) for k in self.cameras)
        if not self.image_ids:
            raise UserError(f"{self.camera_path} lists no images")
        self._models_info: dict[int, Any] | None = None

    def __len__(self) -> int:
        return len(self.image_ids)

    def entries(self, image_id: int) -> list[tuple[int, np.ndarray | None, np.ndarray | None]]:
        """``(obj_id, R_m2c, t_m2c mm)`` of each gt instance of an image (poses None where the
        file has none); an image that ``scene_gt.json`` does not list has none."""
        entries = self.gt.get(str(image_id), [])
        if not isinstance(entries, list):
            raise UserError(f"{self.gt_path}: image {image_id}: expected a list of gt instances")
        return [_gt_entry(e, self.gt_path, image_id, j) for j, e in enumerate(entries)]

    @property
    def labelled(self) -> bool:
        """Whether the first image's mapped instances have ground-truth poses."""
        entries = [e for e in self.entries(self.image_ids[0]) if e[0] in self.objects]
        return bool(entries) and all(R is not None for _, R, _ in entries)

    def instance_keys(self) -> dict[int, str]:
        """``gt index -> key`` of the first image's mapped instances: ``obj_000005`` (the model),
        ``obj_000005#2`` when the object appears twice."""
        names = {j: model_name(obj_id) for j, (obj_id, _, _) in enumerate(self.entries(self.image_ids[0]))
                 if obj_id in self.objects}
        values = list(names.values())
        return {j: (m if values.count(m) == 1 else f"{m}#{j}") for j, m in names.items()}

    def frame_id(self, image_id: int) -> str:
        """``bop/<split>/<scene>/<image id>`` (the ids six digits, as the file names)."""
        return f"bop/{self.scene_dir.parent.name}/{self.scene_dir.name}/{image_id:06d}"

    def _models(self) -> dict[int, Any]:
        if self._models_info is None:
            self._models_info = read_models_info(self.models_info_path)
        return self._models_info

    def frame_crops(self, index: int, min_points: int = MIN_POINTS,
                    min_pixels: int = 0) -> tuple[list[dict[str, Any]], dict[str, int]]:
        """The crops of image ``index`` (in id order) and the counts left out (``few_points``,
        ``unmapped``); a crop has the ground truth where ``scene_gt.json`` has the pose."""
        image_id = self.image_ids[index]
        depth_path = self.scene_dir / "depth" / f"{image_id:06d}.png"
        depth = read_depth(depth_path).astype(np.float64)
        intr, depth_scale = image_camera(self.camera_path, image_id, depth.shape, self.cameras)
        depth *= depth_scale
        counts, crops = {"few_points": 0, "unmapped": 0}, []
        for j, (obj_id, R_m2c, t_m2c) in enumerate(self.entries(image_id)):
            obj = self.objects.get(obj_id)
            if obj is None:
                counts["unmapped"] += 1
                continue
            mask_path = self.scene_dir / "mask_visib" / f"{image_id:06d}_{j:06d}.png"
            select = read_mask(mask_path) > 0
            if select.shape != depth.shape:
                raise UserError(f"{mask_path} is {select.shape[1]}x{select.shape[0]} but {depth_path} is "
                                f"{depth.shape[1]}x{depth.shape[0]}; expected masks of the depth image's size")
            if min_pixels and select.sum() < min_pixels:
                continue
            points = backproject(depth, select, intr)
            if len(points) < min_points:
                counts["few_points"] += 1
                continue
            crop = self._crop(points, select, image_id, j, obj_id, obj)
            if R_m2c is not None:
                crop.update(self._truth(R_m2c, t_m2c, obj_id, obj))
            crops.append(crop)
        return crops, counts

    def _crop(self, points: np.ndarray, select: np.ndarray, image_id: int, j: int, obj_id: int,
              obj: MappedObject) -> dict[str, Any]:
        box = mask_box(select)
        return {"points": points, "category": np.int64(CATEGORIES.index(obj.category)), "handle_visible": True,
                "frame_id": self.frame_id(image_id), "instance_id": np.int64(j), "score": np.float32(1.0),
                "model": model_name(obj_id), "bbox": box, "gt_bbox": box}

    def _truth(self, R_m2c: np.ndarray, t_m2c: np.ndarray, obj_id: int, obj: MappedObject) -> dict[str, Any]:
        centre, extents = model_box(self._models(), self.models_info_path, obj_id, obj)
        R, t, size = nocs_pose(R_m2c, t_m2c, obj, centre, extents)
        return {"R": R.astype(np.float32), "t": t.astype(np.float32), "size": size.astype(np.float32),
                "scale": np.float32(np.linalg.norm(size))}


def model_name(obj_id: int) -> str:
    """``obj_000005``: the name of a BOP model (its file's)."""
    return f"obj_{obj_id:06d}"


# -- a split's crop set ----------------------------------------------------------------------
def list_scenes(split_dir: Path) -> list[Path]:
    """The scene folders (digit names) of a split folder, sorted.

    Raises:
        UserError: The folder does not exist or has no scene folder.
    """
    if not split_dir.is_dir():
        raise UserError(f"BOP split folder {split_dir} does not exist")
    scenes = sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())
    if not scenes:
        raise UserError(f"no scene folders (SCENE/{SCENE_CAMERA}, 6-digit names) in BOP split folder {split_dir}")
    return scenes


def _cache_file(split_dir: Path, scenes: list[Path], settings: dict, cache_dir: str | Path) -> Path:
    """The crop cache of a split: keyed by the settings, the scenes' JSON files (their bytes),
    the images (time and size) and the models_info file."""
    images = [p for s in scenes for sub in ("depth", "mask_visib") for p in sorted((s / sub).glob("*.png"))]
    extra = {"images": files_fingerprint([], images, base=split_dir),
             "models_info_file": files_fingerprint([settings["models_info"]])}
    h = settings_hash(split_dir, scenes, {**settings, **extra}, (f"/{SCENE_CAMERA}", f"/{SCENE_GT}"), ())
    return Path(cache_dir) / f"bop_{split_dir.parent.name}_{split_dir.name}_{h}.npz"


def _crop_scenes(scenes: list[BopScene], name: str, min_points: int, cache_points: int, progress: bool,
                 seed: int) -> tuple[list[np.ndarray], dict[str, list], dict[str, int]]:
    """Every image's crops (clouds sub-sampled), per-field lists and the counts left out."""
    from rfmpose.progress import progress_bar

    rng = np.random.default_rng(seed)
    fields: dict[str, list] = {k: [] for k in (*FIELD_KEYS, *BOX_KEYS, "frame_id", "model")}
    clouds, totals = [], {"few_points": 0, "unmapped": 0}
    frames = [(scene, i) for scene in scenes for i in range(len(scene))]
    for scene, i in progress_bar(frames, f"cropping {name}", "frame", enabled=progress):
        crops, counts = scene.frame_crops(i, min_points)
        for key in totals:
            totals[key] += counts[key]
        for c in crops:
            if "R" not in c:
                raise UserError(f"{scene.gt_path}: image {scene.image_ids[i]}, gt {int(c['instance_id'])}: no "
                                f"cam_R_m2c / cam_t_m2c; a data split needs the ground-truth poses")
        add_crops(crops, clouds, fields, cache_points, rng)
    return clouds, fields, totals


def build_bop_cropset(split_dir: str | Path, objects: Any, models_info: str | Path,
                      min_points: int = MIN_POINTS, cache_points: int = 2048,
                      cache_dir: str | Path | None = None, seed: int = 0, progress: bool = True) -> CropSet:
    """Crop every mapped object of a BOP split folder (cached).

    Args:
        split_dir: The split folder (``ROOT/test``) of scene folders.
        objects: The object map or its spec (:func:`parse_object_map`).
        models_info: The ``models_info.json`` of the models' boxes.
        min_points: Instances with fewer points are skipped (and counted).
        cache_points: Points kept per crop in the cache.
        cache_dir: Where the ``.npz`` goes; None = no cache.
        seed: Seed of the cache sub-sampling.
        progress: Report progress while cropping.
    """
    split_dir, objects = Path(split_dir), parse_object_map(objects)
    scene_dirs = list_scenes(split_dir)
    settings = {"reader": "bop", "min_points": min_points, "cache_points": cache_points, "seed": seed,
                "models_info": str(models_info),
                "objects": {str(k): [v.category, v.align.round(8).tolist()] for k, v in sorted(objects.items())}}
    cache_file = None
    if cache_dir is not None:
        cache_file = _cache_file(split_dir, scene_dirs, settings, cache_dir)
        cs = cached_cropset(cache_file, split_dir, True)
        if cs is not None:
            return cs
    scenes = [BopScene(d, objects, models_info) for d in scene_dirs]
    clouds, fields, totals = _crop_scenes(scenes, split_dir.name, min_points, cache_points, progress, seed)
    cs = stack_crops(clouds, fields, totals["few_points"], sum(len(s) for s in scenes))
    print(f"[rfmpose.data] {cs.summary(str(split_dir))}; left out {totals['unmapped']} instances of objects "
          f"not in {OBJECTS_SETTING}", file=sys.stderr)
    if cache_file is not None:
        save_cropset(cs, cache_file)
    return cs
