"""The BOP-layout reader: a tiny BOP scene of boxes rendered with numpy (3 images, 3 objects, one
left out of the map), its crops' NOCS ground truth, one-line errors, and eval, track and predict
on it through the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rfmpose.cli import main
from rfmpose.data.bop import build_bop_cropset
from rfmpose.errors import UserError

H, W = 96, 128
FX, FY, CX, CY = 200.0, 190.0, 64.0, 48.0
DEPTH_SCALE = 0.1  # PNG value × 0.1 = mm
IMAGE_IDS = (12, 0, 3)  # listed out of order: frames go in image-id order 0, 3, 12
#: Model boxes (mm, model frame), origins off the box centres. Object 1 stands along +z.
MODELS = {1: ((-40, -30, 0), (80, 60, 100)), 2: ((-50, -50, -20), (100, 100, 40)), 3: ((-30, -30, -30), (60, 60, 60))}
#: Object 1's model has +z up: R_align maps model z onto the NOCS y axis (up).
Z_UP = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
OBJECTS = {1: {"category": "mug", "R": Z_UP}, 2: "bowl"}  # object 3 is not mapped
CENTRES_M = {1: (-0.10, 0.0, 0.70), 2: (0.10, 0.03, 0.75), 3: (0.0, -0.10, 0.60)}


def _rotation(axis, degrees) -> np.ndarray:
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    a = np.deg2rad(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _pose(obj_id: int, image_id: int) -> tuple[np.ndarray, np.ndarray]:
    """``R_m2c`` and ``t_m2c`` (mm) of an object in an image (it turns and moves a little)."""
    R = _rotation([1.0, 0.5 * obj_id, 0.2], 25.0 + 10.0 * obj_id + 2.0 * image_id)
    return R, (np.asarray(CENTRES_M[obj_id]) + [0.002 * image_id, 0.0, 0.0]) * 1000.0


def _render(image_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth (m, a wall at 1.5 m behind) and the index of the nearest object per pixel (-1: none)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], -1)  # camera z = 1: ray length = depth
    depth, nearest = np.full((H, W), 1.5), np.full((H, W), -1)
    for j, obj_id in enumerate(MODELS):
        R, t = _pose(obj_id, image_id)
        low, size = (np.asarray(x, np.float64) / 1000.0 for x in MODELS[obj_id])
        origin, direction = R.T @ (-t / 1000.0), rays @ R  # the rays in the model frame
        direction = np.where(np.abs(direction) < 1e-12, 1e-12, direction)
        t1, t2 = (low - origin) / direction, (low + size - origin) / direction
        near, far = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
        hit = (near <= far) & (near > 0) & (near < depth)
        depth[hit], nearest[hit] = near[hit], j
    return depth, nearest


def write_bop(root: Path) -> Path:
    """A BOP dataset at ``root``: ``test/000001`` (3 images) and ``models/models_info.json``."""
    scene = root / "test" / "000001"
    (scene / "depth").mkdir(parents=True)
    (scene / "mask_visib").mkdir()
    cameras, gt = {}, {}
    for image_id in IMAGE_IDS:
        depth, nearest = _render(image_id)
        png = np.round(depth * 1000.0 / DEPTH_SCALE).astype(np.uint16)
        Image.fromarray(png).save(scene / "depth" / f"{image_id:06d}.png")
        for j in range(len(MODELS)):
            mask = np.where(nearest == j, 255, 0).astype(np.uint8)
            Image.fromarray(mask).save(scene / "mask_visib" / f"{image_id:06d}_{j:06d}.png")
        cameras[str(image_id)] = {"cam_K": [FX, 0, CX, 0, FY, CY, 0, 0, 1], "depth_scale": DEPTH_SCALE}
        gt[str(image_id)] = [{"cam_R_m2c": _pose(o, image_id)[0].reshape(-1).tolist(),
                              "cam_t_m2c": _pose(o, image_id)[1].tolist(), "obj_id": o} for o in MODELS]
    (scene / "scene_camera.json").write_text(json.dumps(cameras))
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    info = {str(o): {"min_x": lo[0], "min_y": lo[1], "min_z": lo[2], "size_x": s[0], "size_y": s[1],
                     "size_z": s[2], "diameter": float(np.linalg.norm(s))} for o, (lo, s) in MODELS.items()}
    (root / "models").mkdir()
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    return scene


def expected_truth(obj_id: int, image_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R``, ``t`` and ``size`` (m) of an object in its category's NOCS frame."""
    R_m2c, t_m2c = _pose(obj_id, image_id)
    low, size = (np.asarray(x, np.float64) / 1000.0 for x in MODELS[obj_id])
    align = np.asarray(Z_UP, np.float64) if obj_id == 1 else np.eye(3)
    return R_m2c @ align.T, t_m2c / 1000.0 + R_m2c @ (low + size / 2), np.abs(align) @ size


@pytest.fixture
def bop(tmp_path):
    write_bop(tmp_path)
    return tmp_path


def _cropset(root, objects=OBJECTS, **kw):
    return build_bop_cropset(root / "test", objects, root / "models" / "models_info.json", progress=False, **kw)


def test_crops_hold_the_nocs_ground_truth_and_clouds_on_the_objects(bop, capsys):
    cs = _cropset(bop)
    f = cs.fields
    assert len(cs) == 6 and cs.frames == 3  # 3 images x the 2 mapped objects
    assert "left out 3 instances of objects not in data.objects" in capsys.readouterr().err
    assert list(f["frame_id"][::2]) == [f"bop/test/000001/{i:06d}" for i in (0, 3, 12)]
    assert list(f["model"]) == ["obj_000001", "obj_000002"] * 3
    assert list(f["category"]) == [5, 1] * 3 and list(f["instance_id"]) == [0, 1] * 3
    for i in range(len(cs)):
        obj_id, image_id = int(f["model"][i][-1]), int(f["frame_id"][i][-6:])
        R, t, size = expected_truth(obj_id, image_id)
        np.testing.assert_allclose(f["R"][i], R, atol=1e-6)
        np.testing.assert_allclose(f["t"][i], t, atol=1e-6)
        np.testing.assert_allclose(f["size"][i], size, atol=1e-6)
        assert f["scale"][i] == pytest.approx(np.linalg.norm(size), abs=1e-6)
        # the cloud lies on the surface of the box: inside it, and on one of its faces
        local = (cs.cloud(i) - t) @ R
        assert len(local) > 200 and np.all(np.abs(local) <= size / 2 + 1e-3)
        assert np.all(np.min(size / 2 - np.abs(local), axis=1) < 1e-3)
    assert np.allclose(f["size"][0], [0.08, 0.10, 0.06])  # the mug's height (model z) is its NOCS y
    assert list(f["bbox"][0]) == list(f["gt_bbox"][0]) and f["bbox"][0][2] > f["bbox"][0][0]


def test_the_crop_cache_is_keyed_by_the_object_map(bop):
    cache = bop / "cache"
    first = _cropset(bop, cache_dir=cache)
    again = _cropset(bop, cache_dir=cache)
    np.testing.assert_array_equal(first.points, again.points)
    assert len(list(cache.glob("bop_*.npz"))) == 1
    assert len(_cropset(bop, {1: "mug"}, cache_dir=cache)) == 3
    assert len(list(cache.glob("bop_*.npz"))) == 2


def _break(root, case):
    scene = root / "test" / "000001"
    if case == "no_scene_camera":
        (scene / "scene_camera.json").unlink()
    elif case == "mask_size":
        Image.fromarray(np.zeros((10, 12), np.uint8)).save(scene / "mask_visib" / "000003_000001.png")
    elif case == "models_info_entry":
        path = root / "models" / "models_info.json"
        path.write_text(json.dumps({k: v for k, v in json.loads(path.read_text()).items() if k != "2"}))
    return {"unknown_category": {1: "shoe"}, "R_shape": {1: {"category": "mug", "R": [[1, 0], [0, 1]]}},
            "R_reflection": {2: {"category": "bowl", "R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}},
            "R_scaled": {2: {"category": "bowl", "R": [[2, 0, 0], [0, 2, 0], [0, 0, 2]]}}}.get(case, OBJECTS)


@pytest.mark.parametrize(("case", "message"), [
    ("no_scene_camera", "missing file {scene}/scene_camera.json; expected per image id {{cam_K"),
    ("unknown_category", "data.objects: obj_id 1 is mapped to 'shoe'; expected one of bottle, bowl, camera"),
    ("mask_size", "{scene}/mask_visib/000003_000001.png is 12x10 but {scene}/depth/000003.png is 128x96"),
    ("models_info_entry", "{root}/models/models_info.json: no valid entry for obj_id 2 (mapped to bowl)"),
    ("R_shape", "data.objects: obj_id 1: R=[[1, 0], [0, 1]] is not a rotation; expected 3 rows of 3"),
    ("R_reflection", "obj_id 2: R=[[1, 0, 0], [0, 1, 0], [0, 0, -1]] is not a rotation"),
    ("R_scaled", "obj_id 2: R=[[2, 0, 0], [0, 2, 0], [0, 0, 2]] is not a rotation"),
])
def test_bad_input_is_a_one_line_error(bop, case, message):
    objects = _break(bop, case)
    with pytest.raises(UserError) as info:
        _cropset(bop, objects)
    text = str(info.value)
    assert message.format(scene=bop / "test" / "000001", root=bop) in text and "\n" not in text, text


def test_an_object_map_file_and_its_errors(bop):
    path = bop / "objects.yaml"
    path.write_text("1: {category: mug, R: [[1, 0, 0], [0, 0, 1], [0, -1, 0]]}\n2: bowl\n")
    assert len(_cropset(bop, str(path))) == 6
    (bop / "bad.json").write_text('{"1": "mug",')
    with pytest.raises(UserError, match=r"cannot read object map file .*bad.json"):
        _cropset(bop, str(bop / "bad.json"))
    with pytest.raises(UserError, match="data.objects is not set"):
        _cropset(bop, None)


def test_eval_of_the_centroid_baseline_on_a_bop_split(bop, capsys):
    (bop / "objects.json").write_text(json.dumps({str(k): v for k, v in OBJECTS.items()}))
    run = bop / "run"
    assert main(["eval", "ckpt=baseline:centroid", "data=bop", f"data.root={bop}",
                 f"data.objects={bop / 'objects.json'}", "data.num_workers=0", "data.num_points=256",
                 f"run_dir={run}"]) == 0
    capsys.readouterr()
    records = [json.loads(line) for line in (run / "predictions.jsonl").read_text().splitlines()]
    assert len(records) == 6 and {r["category"] for r in records} == {"mug", "bowl"}
    for r in records:
        R, t, _ = expected_truth(1 if r["category"] == "mug" else 2, int(r["frame_id"][-6:]))
        np.testing.assert_allclose(r["t_gt"], t, atol=1e-6)
        assert r["trans_err_cm"] < 5.0  # the visible surface's mean is within half a box of the centre


TRACK_FAST = ["data.num_points=64", "track.num_candidates=3", "track.steps=2", "sampling.num_candidates=3",
              "sampling.steps=3"]


def test_track_a_bop_scene(bop, capsys):
    scene, run = bop / "test" / "000001", bop / "track"
    objects = "data.objects={1: {category: mug, R: [[1, 0, 0], [0, 0, 1], [0, -1, 0]]}, 2: bowl}"
    assert main(["track", "--seq", str(scene), "data=bop", objects, "ckpt=bundled", f"run_dir={run}", *TRACK_FAST]) == 0
    capsys.readouterr()
    lines = [json.loads(x) for x in (run / "track.jsonl").read_text().splitlines()]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["labelled"] is True and summary["frames"] == 3 and summary["scored"] == 4  # 2 tracked frames
    assert [r["frame_id"] for r in lines] == [f"bop/test/000001/{i:06d}" for i in (0, 0, 3, 3, 12, 12)]
    assert {r["instance"] for r in lines} == {"obj_000001", "obj_000002"}
    assert main(["track", "--seq", str(scene), "ckpt=bundled", f"run_dir={bop / 'run2'}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"the BOP scene {scene} needs a map" in err and "data=bop" in err


def test_predict_reads_a_bop_scene_camera(bop, capsys):
    scene, out = bop / "test" / "000001", bop / "p.json"
    args = ["--mask", str(scene / "mask_visib" / "000012_000001.png"), "--intrinsics", str(scene / "scene_camera.json"),
            "--category", "bowl", "--output", str(out)]
    assert main(["predict", "--depth", str(scene / "depth" / "000012.png"), *args]) == 0
    (estimate,) = json.loads(out.read_text())
    _, t, _ = expected_truth(2, 12)
    assert np.linalg.norm(np.asarray(estimate["t"]) - t) < 0.05  # metres: the depth scale was applied
    (bop / "depth").mkdir()
    shutil.copy(scene / "depth" / "000012.png", bop / "depth" / "000099.png")
    out.unlink()
    assert main(["predict", "--depth", str(bop / "depth" / "000099.png"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{scene / 'scene_camera.json'} has no entry for image id 99" in err
    assert not out.exists()
