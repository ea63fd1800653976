"""Cross-check against cutoop, the Omni6DPose toolkit (``pip install cutoop``, in the dev extra).

a. The Omni6DPose frame of ``tests/data/test_omni6dpose.py`` and a richer frame set written here
   are read with cutoop's own loaders (``Dataset.load_meta / load_depth / load_mask``,
   ``ObjectMetaData.load_json``, ``Pose.to_affine``, ``depth2xyz``) and compared with what
   rfmpose's reader (``rfmpose.data.omni6dpose``) produced for the same objects. The existing
   fixture is NOT in the real format: :data:`KNOWN_DEPARTURES` records how, and a test keeps
   that record exact (it fails when the fixture changes either way).
b. ``rfmpose eval ckpt=baseline:centroid data=omni6dpose eval.strict=true`` is rescored with
   cutoop's ``DetectMatch.criterion`` / ``DetectMatch.metrics`` and compared with
   ``metrics.json``. Where the definitions differ (symmetry labels, ``<`` against ``≤``) the
   tests say so and compare like with like.

cutoop reads EXR through OpenCV: that needs an opencv-python build with OpenEXR (the 4.x wheels;
the 5.x wheels are built without it and ``cv2.imread`` answers None).
"""

import os

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # before cv2's first EXR read (cutoop sets it too)

import pytest

cutoop = pytest.importorskip("cutoop")

import dataclasses  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from cutoop.data_loader import Dataset  # noqa: E402
from cutoop.eval_utils import DetectMatch  # noqa: E402
from cutoop.image_meta import ImageMetaData, ObjectMetaInfo, ObjectPoseInfo, ViewInfo  # noqa: E402
from cutoop.obj_meta import ObjectInfo, ObjectMetaData, ObjectTag  # noqa: E402
from cutoop.rotation import SymLabel  # noqa: E402
from cutoop.transform import depth2xyz  # noqa: E402

pytest.importorskip("OpenEXR")

from rfmpose.categories import CATEGORIES, SYMMETRIC_CATEGORIES  # noqa: E402

HERE = Path(__file__).resolve().parent
#: cutoop's threshold order is the order of rfmpose's keys.
THRESHOLDS = [(5, 2), (5, 5), (10, 2), (10, 5)]
KEYS = ["5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm"]
#: Omni6DPose depth: values over 1000 (m) are invalid. rfmpose drops ``> 1000``; GenPose++'s
#: Omni6DPose loader (``depth[depth > 1e3] = 0``) does the same (cutoop's docs use 1e5).
DEPTH_MAX = 1000.0


# ----------------------------------------------------------------------------------------------
# The existing fixture and how it departs from the real format
# ----------------------------------------------------------------------------------------------

def _existing_write_frame():
    """``_write_frame`` of tests/data/test_omni6dpose.py (loaded, not copied: the same fixture)."""
    spec = importlib.util.spec_from_file_location("_omni6dpose_fixture", HERE / "test_omni6dpose.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module._write_frame


def _required(cls, *skip):
    return {f.name for f in dataclasses.fields(cls)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING} - set(skip)


#: How the fixture of tests/data/test_omni6dpose.py departs from what cutoop 0.1.0 reads: the
#: fields cutoop's dataclasses require (no defaults, so ``load_json`` raises TypeError without
#: them) and the fixture lacks. None of them is read by rfmpose, so rfmpose's reader is not wrong,
#: but the fixture is not a real Omni6DPose frame.
KNOWN_DEPARTURES = {
    "FRAME_meta.json": {"scene_dataset", "env_param", "face_up", "concentrated", "comments",
                        "runtime_seed", "baseline_dis", "emitter_dist_l"},
    "FRAME_meta.json camera": {"quaternion", "translation", "scene_obj_path", "background_image_path",
                               "background_depth_path", "distances", "kind"},
    "FRAME_meta.json objects[*]": {"id", "material", "world_quaternion_wxyz", "world_translation"},
    "FRAME_meta.json objects[*].meta": {"instance_path", "is_background"},
    "Meta/obj_meta.json": {"class_list"},
    "Meta/obj_meta.json instance_dict[*]": {"object_id", "source", "name", "obj_path", "class_label",
                                            "class_name"},
    "Meta/obj_meta.json instance_dict[*].tag": {"datatype", "sceneChanger", "materialOptions", "upAxis"},
    # cutoop lists frames by FRAME_color.png (Dataset.glob_prefix); the fixture writes none.
    "FRAME_color.png": {"missing"},
    # The depth EXR has the single channel R. OpenCV reads it as BGR with B = G = 0 and cutoop's
    # load_depth keeps channel 0 (B): cutoop sees an all-zero depth where rfmpose (Y, then R)
    # reads 0.8 m. A real depth file has the value in B (RGB, or a single Y channel).
    "FRAME_depth.exr channels": {"R"},
}


def _departures(root: Path, prefix: Path) -> dict:
    """What cutoop requires and the frame at ``prefix`` (and ``root/Meta``) lacks."""
    meta = json.loads(Path(f"{prefix}_meta.json").read_text())
    obj_meta = json.loads((root / "Meta" / "obj_meta.json").read_text())
    objs, insts = list(meta["objects"].values()), list(obj_meta["instance_dict"].values())
    out = {
        "FRAME_meta.json": _required(ImageMetaData) - set(meta),
        "FRAME_meta.json camera": _required(ViewInfo) - set(meta["camera"]),
        "FRAME_meta.json objects[*]": set().union(*(_required(ObjectPoseInfo, "mask_id") - set(o) for o in objs)),
        "FRAME_meta.json objects[*].meta": set().union(*(_required(ObjectMetaInfo) - set(o["meta"]) for o in objs)),
        "Meta/obj_meta.json": _required(ObjectMetaData) - set(obj_meta),
        "Meta/obj_meta.json instance_dict[*]": set().union(*(_required(ObjectInfo) - set(i) for i in insts)),
        "Meta/obj_meta.json instance_dict[*].tag": set().union(*(_required(ObjectTag) - set(i["tag"]) for i in insts)),
        "FRAME_color.png": set() if Path(f"{prefix}_color.png").exists() else {"missing"},
    }
    import OpenEXR

    with OpenEXR.File(f"{prefix}_depth.exr") as f:
        channels = set(f.channels())
    out["FRAME_depth.exr channels"] = channels if "B" not in channels and "Y" not in channels else set()
    return {k: v for k, v in out.items() if v}


def _check_cv2_reads_exr(path):
    import cv2

    if cv2.imread(str(path), cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH) is None:
        pytest.fail(f"opencv-python {cv2.__version__} cannot read EXR (built without OpenEXR, as the 5.x "
                    "wheels are), so cutoop cannot read Omni6DPose depth and masks: pip install 'opencv-python<5'")


def test_existing_fixture_departs_from_the_real_format_exactly_as_recorded(tmp_path):
    prefix = _existing_write_frame()(tmp_path)
    _check_cv2_reads_exr(f"{prefix}_mask.exr")
    assert _departures(tmp_path, prefix) == KNOWN_DEPARTURES, (
        "the Omni6DPose fixture of tests/data/test_omni6dpose.py changed: update KNOWN_DEPARTURES")
    with pytest.raises(TypeError, match="missing 8 required positional arguments"):
        Dataset.load_meta(f"{prefix}_meta.json")
    with pytest.raises(TypeError, match="class_list"):
        ObjectMetaData.load_json(str(tmp_path / "Meta" / "obj_meta.json"))
    assert not Dataset.load_depth(f"{prefix}_depth.exr").any()  # channel B of an R-only file
    assert Dataset.glob_prefix(str(tmp_path)) == []
    # What cutoop does read right: the mask (channel R) and its ids.
    assert set(np.unique(Dataset.load_mask(f"{prefix}_mask.exr"))) == {0, 3, 7}


# ----------------------------------------------------------------------------------------------
# Frames in the full format: the existing one completed, and a richer set
# ----------------------------------------------------------------------------------------------

def _placeholders(name: str, class_of: dict) -> dict:
    """Values for the fields cutoop requires and rfmpose does not read (never read by either)."""
    return {
        "frame": {"scene_dataset": "fixture", "env_param": {}, "face_up": True, "concentrated": False,
                  "comments": "", "runtime_seed": 0, "baseline_dis": 0, "emitter_dist_l": 0},
        "camera": {"quaternion": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0], "scene_obj_path": "",
                   "background_image_path": "", "background_depth_path": "", "distances": [], "kind": "real"},
        "object": {"id": 0, "material": [], "world_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0],
                   "world_translation": [0.0, 0.0, 0.0]},
        "object_meta": {"instance_path": "", "is_background": False},
        "instance": {"object_id": name, "source": "real", "name": name, "obj_path": "",
                     **class_of.get(name, {"class_label": 0, "class_name": ""})},
        "tag": {"datatype": "test", "sceneChanger": False, "materialOptions": [], "upAxis": []},
    }


def _write_rgb_exr(path, image):
    """A float32 EXR with the value in R, G and B, as a renderer writes it."""
    import OpenEXR

    px = np.ascontiguousarray(image, np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {c: px for c in "RGB"}).write(str(path))


def _read_r(path) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        return np.array(f.channels()["R"].pixels, np.float32)


def _complete(root: Path, prefix: Path) -> None:
    """Fill what cutoop requires into a frame and ``root/Meta/obj_meta.json``, leaving every value
    rfmpose reads as it was; depth and mask become RGB EXRs of the same values."""
    meta = json.loads(Path(f"{prefix}_meta.json").read_text())
    for key, value in _placeholders("", {})["frame"].items():
        meta.setdefault(key, value)
    for key, value in _placeholders("", {})["camera"].items():
        meta["camera"].setdefault(key, value)
    class_of = {}
    for i, obj in enumerate(meta["objects"].values()):
        for key, value in {**_placeholders("", {})["object"], "id": i + 1}.items():
            obj.setdefault(key, value)
        for key, value in _placeholders("", {})["object_meta"].items():
            obj["meta"].setdefault(key, value)
        class_of[obj["meta"]["oid"]] = {k: obj["meta"][k] for k in ("class_label", "class_name")}
    Path(f"{prefix}_meta.json").write_text(json.dumps(meta))
    om_path = root / "Meta" / "obj_meta.json"
    obj_meta = json.loads(om_path.read_text())
    obj_meta.setdefault("class_list", [])
    for name, inst in obj_meta["instance_dict"].items():
        for key, value in _placeholders(name, class_of)["instance"].items():
            inst.setdefault(key, value)
        for key, value in _placeholders(name, class_of)["tag"].items():
            inst["tag"].setdefault(key, value)
    om_path.write_text(json.dumps(obj_meta))
    for kind in ("depth", "mask"):
        image = _read_r(f"{prefix}_{kind}.exr")
        _write_rgb_exr(f"{prefix}_{kind}.exr", image)
    from PIL import Image

    Image.fromarray(np.zeros((*image.shape, 3), np.uint8)).save(f"{prefix}_color.png")


H, W = 48, 64
INTRINSICS = {"fx": 60.0, "fy": 62.0, "cx": 31.5, "cy": 23.5, "width": W, "height": H}
#: Top-left corners of the 10×10-pixel object slots of a frame.
SLOTS = [(r, c) for r in (2, 19, 36) for c in (2, 18, 34, 50)]
CLASS_LABEL = {"bottle": 1, "bowl": 2, "camera": 3, "can": 4, "laptop": 5, "mug": 9, "shoe": 40}
#: The symmetry tag of each class in the frame set's object meta (cans are flip-symmetric).
TAG = {"bottle": "y-cone", "bowl": "y-cone", "can": "y-cylinder", "camera": "none", "laptop": "none",
       "mug": "none", "shoe": "none"}
#: frame -> objects ``(class, tilt in degrees, translation offset from the visible points'
#: centroid in cm, valid)``. The centroid baseline predicts the identity and (about) the
#: centroid, so tilt and offset are its errors; they stay ≥ 0.4 away from every threshold. A
#: tilt of 183 is an upside-down can (a flip about x, then 3°).
FRAMES = {
    "scene_0001/0000": [("bottle", 3.0, 1.0, True), ("bowl", 7.0, 3.5, True), ("camera", 4.0, 1.2, True),
                        ("can", 12.0, 0.6, True), ("laptop", 2.0, 6.5, True), ("shoe", 1.0, 1.0, True)],
    "scene_0001/0001": [("mug", 4.5, 4.0, True), ("camera", 8.5, 1.5, True), ("laptop", 6.0, 3.0, True),
                        ("bottle", 1.5, 8.0, True), ("can", 183.0, 1.0, True), ("mug", 2.0, 1.0, False)],
    "scene_0002/0000": [("bowl", 3.5, 1.4, True), ("mug", 9.0, 1.0, True), ("mug", 20.0, 2.5, True),
                        ("camera", 2.5, 4.5, True), ("laptop", 11.0, 0.9, True), ("bottle", 6.5, 4.2, True),
                        ("can", 4.0, 2.8, True)],
}


def _object_pose(rng, name, tilt, centroid, offset_cm):
    """``(quaternion_wxyz, translation)`` of an object whose identity-rotation error is ``tilt``."""
    if tilt > 180:  # upside down: a half turn about x, then the rest
        rot = Rotation.from_rotvec([np.radians(tilt), 0.0, 0.0])
    elif name in SYMMETRIC_CATEGORIES:  # tilt the y axis, after any spin about it
        axis = np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), 0.0, np.sin(a)])
        rot = Rotation.from_rotvec(axis * np.radians(tilt)) * Rotation.from_rotvec([0, rng.uniform(0, 6), 0])
    else:
        axis = rng.normal(size=3)
        rot = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(tilt))
    x, y, z, w = rot.as_quat()
    direction = rng.normal(size=3)
    t = centroid + direction / np.linalg.norm(direction) * offset_cm / 100.0
    return [float(w), float(x), float(y), float(z)], [float(v) for v in t]


def _write_frame_set(root: Path) -> list[Path]:
    """The frames of :data:`FRAMES` under ``root/ROPE`` in the full format, and their object meta."""
    rng, instances, prefixes = np.random.default_rng(0), {}, []
    for frame, objects in FRAMES.items():
        prefix = root / "ROPE" / frame
        prefix.parent.mkdir(parents=True, exist_ok=True)
        depth, mask, meta = np.zeros((H, W), np.float32), np.zeros((H, W), np.float32), {}
        for slot, (name, tilt, offset, valid) in enumerate(objects):
            mask_id, (r, c), z = slot + 1, SLOTS[slot], 0.55 + 0.05 * slot
            depth[r:r + 10, c:c + 10], mask[r:r + 10, c:c + 10] = z, mask_id / 255.0
            depth[r, c:c + 10 * (slot % 2)] = 5000.0  # invalid (> 1000 m) on every other object
            depth[r + 4:r + 6, c + 4:c + 6] = 0.0 if slot % 3 == 0 else z  # a hole
            v, u = np.nonzero((mask == mask_id / np.float32(255)) & (depth > 0) & (depth <= DEPTH_MAX))
            centroid = np.array([((u - INTRINSICS["cx"]) * z / INTRINSICS["fx"]).mean(),
                                 ((v - INTRINSICS["cy"]) * z / INTRINSICS["fy"]).mean(), z])
            quat, t = _object_pose(rng, name, tilt, centroid, offset)
            oid = f"real-{name}_{frame.replace('/', '-')}-{mask_id}"
            dims, scale = rng.uniform(0.05, 0.3, 3), [0.5, 0.5, 0.5] if slot % 2 else [1.0, 1.0, 1.0]
            meta[f"{mask_id}_{name}"] = {
                "meta": {"oid": oid, "class_name": name, "class_label": CLASS_LABEL[name], "scale": scale,
                         "bbox_side_len": (np.asarray(scale) * dims).tolist(), "instance_path": "",
                         "is_background": False},
                "quaternion_wxyz": quat, "translation": t, "is_valid": valid, "id": mask_id, "material": [],
                "world_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0], "world_translation": [0.0, 0.0, 0.0]}
            instances[oid] = {**_placeholders(oid, {})["instance"], "class_label": CLASS_LABEL[name],
                              "class_name": name, "dimensions": dims.tolist(),
                              "tag": {**_placeholders(oid, {})["tag"],
                                      "symmetry": dataclasses.asdict(SymLabel.from_str(TAG[name]))}}
        full = {**_placeholders("", {})["frame"], "objects": meta,
                "camera": {**_placeholders("", {})["camera"], "intrinsics": INTRINSICS}}
        Path(f"{prefix}_meta.json").write_text(json.dumps(full))
        _write_rgb_exr(f"{prefix}_depth.exr", depth)
        _write_rgb_exr(f"{prefix}_mask.exr", mask)
        from PIL import Image

        Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(f"{prefix}_color.png")
        prefixes.append(prefix)
    (root / "Meta").mkdir(exist_ok=True)
    (root / "Meta" / "real_obj_meta.json").write_text(json.dumps({"class_list": [], "instance_dict": instances}))
    return prefixes


# ----------------------------------------------------------------------------------------------
# a. What cutoop reads against what rfmpose reads
# ----------------------------------------------------------------------------------------------

def _cutoop_objects(root: Path, prefix: Path) -> list[dict]:
    """Every object of a frame as cutoop's loaders read it (its docs' recipe)."""
    meta = Dataset.load_meta(f"{prefix}_meta.json")
    objmeta = {}
    for name in ("obj_meta.json", "real_obj_meta.json"):
        if (root / "Meta" / name).exists():
            objmeta.update(ObjectMetaData.load_json(str(root / "Meta" / name)).instance_dict)
    depth = Dataset.load_depth(f"{prefix}_depth.exr").copy()
    depth[depth > DEPTH_MAX] = 0
    mask = Dataset.load_mask(f"{prefix}_mask.exr")
    xyz = depth2xyz(depth, meta.camera.intrinsics)
    out = []
    for obj in meta.objects:
        info = objmeta.get(obj.meta.oid)  # the fixture's shoe has no object meta
        sel = (mask == obj.mask_id) & (depth > 0)
        size = np.asarray(obj.meta.scale) * np.asarray(info.dimensions) if info else None
        out.append({"obj": obj, "info": info, "affine": obj.pose().to_affine(), "points": xyz[sel],
                    "size": size, "intrinsics": meta.camera.intrinsics})
    return out


def _frame_sets(root: Path, which: str) -> list[Path]:
    if which == "existing":
        prefix = _existing_write_frame()(root)
        _complete(root, prefix)
        return [prefix]
    return _write_frame_set(root)


@pytest.mark.parametrize("which", ["existing", "frame_set"])
def test_cutoop_reads_what_rfmpose_reads(tmp_path, which):
    from rfmpose.data.omni6dpose import crop_omni_frame, load_obj_meta, read_exr, read_meta_json

    prefixes = _frame_sets(tmp_path, which)
    _check_cv2_reads_exr(f"{prefixes[0]}_depth.exr")
    assert Dataset.glob_prefix(str(tmp_path)) == sorted(f"{p}_" for p in prefixes)
    om = load_obj_meta([tmp_path / "Meta" / "obj_meta.json", tmp_path / "Meta" / "real_obj_meta.json"])
    compared = 0
    for prefix in prefixes:
        crops, _ = crop_omni_frame(prefix, om)
        ours = {int(c["instance_id"]): c for c in crops}
        k = read_meta_json(f"{prefix}_meta.json")["camera"]["intrinsics"]
        np.testing.assert_array_equal(Dataset.load_mask(f"{prefix}_mask.exr"),
                                      np.round(read_exr(f"{prefix}_mask.exr") * 255).astype(np.uint8))
        for c in _cutoop_objects(tmp_path, prefix):
            obj = c["obj"]
            assert dataclasses.asdict(c["intrinsics"]) == {key: k[key] for key in ("fx", "fy", "cx", "cy",
                                                                                    "width", "height")}
            kept = obj.is_valid and obj.meta.class_name in CATEGORIES and len(c["points"]) >= 50
            assert (obj.mask_id in ours) == kept, (prefix, obj.mask_id)
            if not kept:
                continue
            mine = ours[obj.mask_id]
            np.testing.assert_allclose(mine["R"], c["affine"][:3, :3], atol=1e-6)
            np.testing.assert_allclose(mine["t"], c["affine"][:3, 3], atol=1e-7)
            np.testing.assert_allclose(mine["size"], c["size"], rtol=1e-6)
            np.testing.assert_allclose(mine["size"], obj.meta.bbox_side_len, rtol=1e-6)
            np.testing.assert_allclose(mine["points"], c["points"], atol=1e-6)  # same pixels, same order
            assert mine["category"] == CATEGORIES.index(obj.meta.class_name) and mine["model"] == obj.meta.oid
            sym = dataclasses.asdict(c["info"].tag.symmetry)
            assert mine["symmetry"] == "any={any} x={x} y={y} z={z}".format(**sym)
            compared += 1
    assert compared == (1 if which == "existing" else 17)


# ----------------------------------------------------------------------------------------------
# b. rfmpose eval rescored by cutoop
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def omni_eval(tmp_path_factory):
    """``rfmpose eval`` of the centroid baseline on the frame set (strict thresholds)."""
    from rfmpose.cli import main

    root = tmp_path_factory.mktemp("omni")
    prefixes = _write_frame_set(root)
    _check_cv2_reads_exr(f"{prefixes[0]}_depth.exr")
    run = root / "run"
    assert main(["eval", "ckpt=baseline:centroid", "data=omni6dpose", f"data.root={root}", f"run_dir={run}",
                 "data.num_workers=0", "data.batch_size=8", "eval.strict=true", "eval.map=false"]) == 0
    records = [json.loads(line) for line in (run / "predictions.jsonl").read_text().splitlines()]
    return root, json.loads((run / "metrics.json").read_text()), records


def _rfmpose_symmetry(name: str) -> SymLabel:
    """rfmpose's eval in cutoop's terms: it ignores the objects' symmetry tags and follows the NOCS
    rule, the y-axis angle for bottle, bowl and can (and a mug with a hidden handle; Omni6DPose
    samples always have ``handle_visible=True``), the full angle otherwise. That is cutoop's
    ``y-cone`` (``rot_diff_axis`` about y) and ``none``."""
    return SymLabel.from_str("y-cone" if name in SYMMETRIC_CATEGORIES else "none")


def _cutoop_match(root: Path, records: list[dict], own_tags: bool) -> tuple:
    """A :class:`DetectMatch` of the eval's predictions against the ground truth that cutoop's
    loaders read (matched by frame and mask id), and each record's object."""
    gt = {}
    for prefix in Dataset.glob_prefix(str(root / "ROPE")):
        frame = "Omni6DPose/" + "/".join(Path(prefix).parts[-3:])[:-1]
        for c in _cutoop_objects(root, Path(prefix[:-1])):
            gt[frame, c["obj"].mask_id] = c
    objs = [gt[r["frame_id"], r["instance_id"]] for r in records]
    pred = np.tile(np.eye(4), (len(records), 1, 1))
    pred[:, :3, :3] = [r["R_pred"] for r in records]
    pred[:, :3, 3] = [r["t_pred"] for r in records]
    sym = [c["info"].tag.symmetry if own_tags else _rfmpose_symmetry(c["obj"].meta.class_name) for c in objs]
    # float64: cutoop's Pose.to_affine is float32 and its criterion then removes the scale
    # (sRTdestruct) in float32, which moves small geodesic angles by up to ~3e-5°; rfmpose does
    # that step in float64. Same input values, rfmpose's precision: compared to 1e-6.
    size = np.stack([c["size"] for c in objs])
    match = DetectMatch(gt_affine=np.stack([c["affine"] for c in objs]).astype(np.float64), gt_size=size,
                        gt_sym_labels=sym, gt_class_labels=np.array([c["info"].class_label for c in objs]),
                        pred_affine=pred, pred_size=size)
    return match, objs


def _cutoop_errors(match: DetectMatch) -> tuple:
    # use_precise_rot_error: cutoop's analytic symmetric error (rot_diff_sym), the y-axis angle
    # for a y-cone as rfmpose computes it. Its default (calibrate_rotation, then the plain angle)
    # snaps continuous symmetries to 2π/100 steps and answers up to ~1.8° more. No IoU: the
    # baseline predicts no size.
    _, deg, cm = match.criterion(computeIOU=False, use_precise_rot_error=True)
    return deg, cm


def test_eval_reads_the_ground_truth_cutoop_reads(omni_eval):
    root, metrics, records = omni_eval
    assert metrics["num_instances"] == len(records) == 17  # no shoe, no invalid mug
    _, objs = _cutoop_match(root, records, own_tags=False)
    for r, c in zip(records, objs):
        assert r["category"] == c["obj"].meta.class_name
        np.testing.assert_allclose(r["R_gt"], c["affine"][:3, :3], atol=1e-6)
        np.testing.assert_allclose(r["t_gt"], c["affine"][:3, 3], atol=1e-7)


def test_eval_accuracies_match_cutoop(omni_eval):
    """metrics.json against cutoop's ``DetectMatch.metrics`` on the same predictions and the
    ground truth cutoop read, with rfmpose's symmetry rule (like with like)."""
    root, metrics, records = omni_eval
    assert metrics["accuracy"]["strict"] is True  # rfmpose `<` = cutoop's `<`
    match, objs = _cutoop_match(root, records, own_tags=False)
    deg, cm = _cutoop_errors(match)
    np.testing.assert_allclose(deg, [r["rot_err_deg"] for r in records], atol=1e-6)
    np.testing.assert_allclose(cm, [r["trans_err_cm"] for r in records], atol=1e-6)
    res = match.metrics(pose_thresholds=THRESHOLDS, criterion=(np.zeros(len(deg)), deg, cm))
    name_of = {c["info"].class_label: c["obj"].meta.class_name for c in objs}
    assert sorted(name_of[label] for label in res.class_metrics) == sorted(CATEGORIES)
    acc = metrics["accuracy"]
    for label, cls in res.class_metrics.items():
        ours = acc["per_category"][name_of[label]]
        assert [ours[k] for k in KEYS] == pytest.approx(cls.pose_acc, abs=1e-12), name_of[label]
        assert ours["rot_err"] == pytest.approx(cls.deg_mean, abs=1e-6)
        assert ours["trans_err"] == pytest.approx(cls.sht_mean, abs=1e-6)
    assert [acc["mean"][k] for k in KEYS] == pytest.approx(res.class_means.pose_acc, abs=1e-12)
    assert acc["mean"]["rot_err"] == pytest.approx(res.class_means.deg_mean, abs=1e-6)
    assert acc["mean"]["trans_err"] == pytest.approx(res.class_means.sht_mean, abs=1e-6)
    # The frame set is not degenerate: every threshold has hits and misses.
    assert all(0 < acc["mean"][k] < 1 for k in KEYS)


def test_symmetry_tags_are_a_definition_difference(omni_eval):
    """With the objects' own symmetry tags (Omni6DPose's protocol) cutoop differs from rfmpose
    exactly where a tag is not rfmpose's NOCS rule and it matters: the upside-down can, tagged
    y-cylinder (flip-symmetric), is a 3° error for cutoop and 177° for rfmpose."""
    root, metrics, records = omni_eval
    match, objs = _cutoop_match(root, records, own_tags=True)
    deg, _ = _cutoop_errors(match)
    ours = np.array([r["rot_err_deg"] for r in records])
    differ = [(r["category"], round(float(a), 3), round(float(b), 3))
              for r, a, b in zip(records, ours, deg) if abs(a - b) > 1e-6]
    assert differ == [("can", 177.0, 3.0)]


def test_strict_thresholds_are_cutoops_and_plain_ones_are_not():
    """At errors exactly on the thresholds: cutoop counts ``<``, as rfmpose's ``strict=True``;
    rfmpose's default (``≤``, the NOCS code's) counts them in."""
    import torch

    from rfmpose.metrics.pose_accuracy import PoseAccuracy

    deg = np.array([5.0, 4.0, 10.0, 4.0, 9.0, 0.5])
    cm = np.array([1.0, 2.0, 4.0, 5.0, 5.0, 0.5])
    cat = np.zeros(len(deg), np.int64)
    eye = np.tile(np.eye(4), (len(deg), 1, 1))
    match = DetectMatch(gt_affine=eye, gt_size=np.ones((len(deg), 3)), gt_sym_labels=[SymLabel.from_str("none")] * 6,
                        gt_class_labels=cat, pred_affine=eye, pred_size=np.ones((len(deg), 3)))
    theirs = match.metrics(pose_thresholds=THRESHOLDS, criterion=(np.zeros(len(deg)), deg, cm)).class_means.pose_acc
    results = {}
    for strict in (True, False):
        metric = PoseAccuracy(strict=strict)
        metric.update({"rot_err": torch.tensor(deg), "trans_err": torch.tensor(cm)}, {"category": torch.tensor(cat)})
        results[strict] = [metric.summary()["mean"][k] for k in KEYS]
    assert results[True] == pytest.approx(theirs, abs=1e-12)
    assert theirs == pytest.approx([1 / 6, 2 / 6, 2 / 6, 3 / 6])
    assert results[False] == pytest.approx([3 / 6, 4 / 6, 3 / 6, 6 / 6])
