"""Hand-made fixtures in the real CAMERA25 (3-channel depth) and REAL275 layouts."""

import pickle
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rfmpose.data.camera import CAMERA_INTRINSICS, REAL_INTRINSICS
from rfmpose.data.crops import build_cropset, crop_frame
from rfmpose.data.dataset import ObjectDataset
from rfmpose.data.readers import read_depth
from rfmpose.errors import UserError

H, W = 48, 64


def _label(instances):
    n = len(instances)
    return {
        "class_ids": [c for _, c, _, _ in instances], "instance_ids": [i for i, _, _, _ in instances],
        "model_list": [m for _, _, m, _ in instances],
        "size": np.tile(np.array([[0.5, 0.7, 0.5]], np.float32), (n, 1)),
        "scales": np.array([0.1 * (k + 1) for k in range(n)], np.float32),
        "rotations": np.stack([np.eye(3, dtype=np.float32)] * n),
        "translations": np.array([[0.01 * k, -0.02, 0.5 + 0.1 * k] for k in range(n)], np.float32),
        "handle_visibility": [h for _, _, _, h in instances],
        "bboxes": np.zeros((n, 4), np.int32),
    }


def _scene(rng):
    depth = rng.integers(400, 900, (H, W)).astype(np.uint16)
    mask = np.full((H, W), 255, np.uint8)
    mask[5:25, 5:30] = 1  # 500 px
    mask[30:45, 35:60] = 2  # 375 px
    mask[2:4, 50:55] = 3  # 10 px: too few points
    depth[10, 10] = 0
    return depth, mask


def make_camera_frame(root: Path, rng):
    folder = root / "CAMERA" / "val" / "00000"
    folder.mkdir(parents=True)
    depth, mask = _scene(rng)
    d = depth.astype(np.int64).copy()
    d[12, 12] = 32001  # CAMERA's "no depth"
    bgr_g, bgr_r = d // 256, d % 256  # ch1 = high byte, ch2 = low byte (BGR order)
    rgb = np.stack([bgr_r, bgr_g, np.zeros_like(d)], -1).astype(np.uint8)
    Image.fromarray(rgb).save(folder / "0000_depth.png")
    m3 = np.stack([mask, np.zeros_like(mask), np.zeros_like(mask)], -1)  # BGR channel 2 = red
    Image.fromarray(m3).save(folder / "0000_mask.png")
    (folder / "0000_meta.txt").write_text(
        "1 6 03797390 mugA\n2 1 02876657 bottleB\n3 4 02946921 canC\n")
    insts = [(1, 6, "03797390_mugA", 0), (2, 1, "02876657_bottleB", 1), (3, 4, "02946921_canC", 1)]
    (folder / "0000_label.pkl").write_bytes(pickle.dumps(_label(insts)))
    return folder / "0000", depth, mask


def make_real_frame(root: Path, rng):
    folder = root / "Real" / "test" / "scene_1"
    folder.mkdir(parents=True)
    depth, mask = _scene(rng)
    Image.fromarray(depth).save(folder / "0000_depth.png")
    Image.fromarray(mask).save(folder / "0000_mask.png")
    (folder / "0000_meta.txt").write_text("1 6 mug_daniel_norm\n2 1 bottle_red_stanford_norm\n3 4 can_x\n")
    insts = [(1, 6, "mug_daniel_norm", 1), (2, 1, "bottle_red_stanford_norm", 1), (3, 4, "can_x", 1)]
    (folder / "0000_label.pkl").write_bytes(pickle.dumps(_label(insts)))
    return folder / "0000", depth, mask


def _expected(depth, mask, inst, k):
    v, u = np.nonzero((mask == inst) & (depth > 0))
    z = depth[v, u] / 1000.0
    return np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], 1)


def test_camera_layout(tmp_path, capsys):
    rng = np.random.default_rng(0)
    prefix, depth, mask = make_camera_frame(tmp_path, rng)
    d = read_depth(f"{prefix}_depth.png")
    expect = depth.copy()
    expect[12, 12] = 0
    np.testing.assert_array_equal(d, expect)
    crops, skipped = crop_frame(prefix, "camera")
    assert skipped == 1 and len(crops) == 2
    e = expect
    np.testing.assert_allclose(crops[0]["points"], _expected(e, mask, 1, CAMERA_INTRINSICS), atol=1e-6)
    assert len(crops[0]["points"]) == 500 - 2  # (10, 10) is 0 and (12, 12) is 32001
    assert crops[0]["frame_id"] == "CAMERA/val/00000/0000"
    assert crops[0]["handle_visible"] is False and crops[1]["handle_visible"] is True
    assert crops[0]["model"] == "03797390_mugA"
    cs = build_cropset(tmp_path / "CAMERA" / "val", progress=False)
    assert len(cs) == 2 and cs.skipped == 1
    assert "skipped 1 instances" in capsys.readouterr().err


def test_real_layout_and_sampling(tmp_path):
    prefix, depth, mask = make_real_frame(tmp_path, np.random.default_rng(1))
    cs = build_cropset(tmp_path / "Real" / "test", cache_dir=tmp_path / "cache", progress=False)
    assert cs.fields["frame_id"][0] == "Real/test/scene_1/0000"
    np.testing.assert_allclose(cs.cloud(1), _expected(depth, mask, 2, REAL_INTRINSICS), atol=1e-6)
    np.testing.assert_allclose(cs.fields["size"][1], np.array([0.5, 0.7, 0.5]) * 0.2, rtol=1e-6)
    # 1024 points from 375: with replacement; 128 from 499: without replacement
    big = ObjectDataset(cs, 1024)[1]["points"].numpy()
    assert big.shape == (1024, 3)
    cloud = {tuple(r) for r in cs.cloud(1).tolist()}
    drawn = {tuple(r) for r in big.tolist()}
    assert drawn <= cloud and 300 < len(drawn) < 375  # with replacement: repeats, most covered
    small = ObjectDataset(cs, 128)[0]["points"].numpy()
    assert len(np.unique(small, axis=0)) == 128
    # deterministic at evaluation, fresh draws in training
    np.testing.assert_array_equal(ObjectDataset(cs, 128)[0]["points"], ObjectDataset(cs, 128)[0]["points"])
    tr = ObjectDataset(cs, 128, train=True)
    assert not np.array_equal(tr[0]["points"], tr[0]["points"])
    # the cache is reused, and new settings make a new cache file
    cached = build_cropset(tmp_path / "Real" / "test", cache_dir=tmp_path / "cache", progress=False)
    np.testing.assert_array_equal(cached.points, cs.points)
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 1
    build_cropset(tmp_path / "Real" / "test", min_points=5, cache_dir=tmp_path / "cache", progress=False)
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2


def test_mug_recentring(tmp_path):
    prefix, _, _ = make_real_frame(tmp_path, np.random.default_rng(2))
    T0, s0 = np.array([0.1, 0.0, 0.0]), 1.25
    crops, _ = crop_frame(prefix, "real", mug_meta={"mug_daniel_norm": (T0, s0)})
    plain, _ = crop_frame(prefix, "real")
    s = 0.1 * s0
    np.testing.assert_allclose(crops[0]["t"], plain[0]["t"] + s * T0, atol=1e-6)
    assert float(crops[0]["scale"]) == pytest.approx(s)
    np.testing.assert_array_equal(crops[1]["t"], plain[1]["t"])  # bottles untouched


def test_detections(tmp_path):
    prefix, depth, mask = make_real_frame(tmp_path, np.random.default_rng(3))
    det_dir = tmp_path / "mrcnn"
    det_dir.mkdir()
    pm = np.zeros((H, W, 2), bool)
    pm[..., 0] = mask == 2  # a bottle, matched
    pm[20:30, 0:20, 1] = True  # a "mug" detection mostly off the GT mug: unmatched
    pm[..., 1] &= mask != 1
    det = {"pred_masks": pm, "pred_class_ids": np.array([1, 6]), "pred_scores": np.array([0.9, 0.4])}
    (det_dir / "results_test_scene_1_0000.pkl").write_bytes(pickle.dumps(det))
    crops, _ = crop_frame(prefix, "real", detections=det_dir)
    assert [int(c["instance_id"]) for c in crops] == [2, -1]
    assert float(crops[0]["score"]) == pytest.approx(0.9)
    np.testing.assert_array_equal(crops[1]["R"], np.eye(3))
    assert int(crops[1]["category"]) == 5
    with pytest.raises(UserError, match="no detection file"):
        crop_frame(prefix, "real", detections=tmp_path)


def test_missing_and_corrupt_files_name_the_path(tmp_path):
    prefix, _, _ = make_real_frame(tmp_path, np.random.default_rng(4))
    depth_path = Path(f"{prefix}_depth.png")
    good = depth_path.read_bytes()
    depth_path.write_bytes(good[:100])  # truncated PNG
    with pytest.raises(UserError, match=str(depth_path)):
        build_cropset(tmp_path / "Real" / "test", progress=False)
    depth_path.unlink()
    with pytest.raises(UserError, match=f"missing file {depth_path}"):
        build_cropset(tmp_path / "Real" / "test", progress=False)
    depth_path.write_bytes(good)
    label = Path(f"{prefix}_label.pkl")
    label.write_bytes(b"not a pickle")
    with pytest.raises(UserError, match=str(label)):
        crop_frame(prefix, "real")
    label.write_bytes(pickle.dumps({"class_ids": []}))
    with pytest.raises(UserError, match="lacks keys"):
        crop_frame(prefix, "real")
    with pytest.raises(UserError, match="does not exist"):
        build_cropset(tmp_path / "nowhere")


GOOD = [(1, 6, "mug_daniel_norm", 1), (2, 1, "bottle_red_stanford_norm", 1), (3, 4, "can_x", 1)]


@pytest.mark.parametrize("change, message", [
    ({"instance_ids": 5}, r"instance_ids is 5; expected a list of integers"),
    ({"instance_ids": ["a", "b", "c"]}, r"instance_ids is \['a', 'b', 'c'\]"),
    ({"rotations": np.zeros((2, 3, 3))}, r"rotations has 2 entries but instance_ids has 3"),
    ({"rotations": np.zeros((3, 3))}, r"rotations has shape \(3, 3\); expected \(3, 3, 3\)"),
    ({"translations": np.zeros((3, 2))}, r"translations has shape \(3, 2\); expected \(3, 3\)"),
    ({"size": np.zeros(3)}, r"size has shape \(3,\); expected \(3, 3\)"),
    ({"scales": ["a", "b", "c"]}, r"scales is not numeric"),
    ({"scales": np.array([np.nan, 1, 1])}, r"scales of instance 0 is NaN or Inf"),
    ({"scales": np.array([0.1, 0.0, 1])}, r"scales\[1\]=0.0; expected a positive scale"),
    ({"class_ids": [7, 1, 4]}, r"class_ids\[0\]=7 is not a NOCS class; expected 1=bottle, .*6=mug"),
    ({"class_ids": [6, 0, 4]}, r"class_ids\[1\]=0 is not a NOCS class"),
    ({"class_ids": ["mug", 1, 4]}, r"class_ids is \['mug', 1, 4\]; expected a list of integers"),
    ({"model_list": ["a"]}, r"model_list has 1 entries but instance_ids has 3"),
    ({"handle_visibility": [1]}, r"handle_visibility has 1 entries"),
])
def test_label_of_the_wrong_schema_names_the_file_and_the_key(tmp_path, change, message):
    prefix, _, _ = make_real_frame(tmp_path, np.random.default_rng(5))
    label = Path(f"{prefix}_label.pkl")
    label.write_bytes(pickle.dumps({**_label(GOOD), **change}))
    with pytest.raises(UserError, match=f"label file {label}: {message}"):
        crop_frame(prefix, "real")


def test_labelled_instance_absent_from_the_mask_is_skipped_and_counted(tmp_path):
    prefix, _, _ = make_real_frame(tmp_path, np.random.default_rng(6))
    Path(f"{prefix}_label.pkl").write_bytes(pickle.dumps(_label(GOOD + [(9, 2, "bowl_absent", 1)])))
    crops, skipped = crop_frame(prefix, "real")
    assert [int(c["instance_id"]) for c in crops] == [1, 2] and skipped == 2  # id 3 (10 px) and id 9


@pytest.mark.parametrize("change, message", [
    (lambda d: [d], r"cannot read detection file .*TypeError"),
    (lambda d: {"pred_masks": d["pred_masks"]}, r"cannot read detection file .*KeyError: 'pred_class_ids'"),
    (lambda d: {**d, "pred_masks": np.moveaxis(d["pred_masks"], -1, 0)},
     r"pred_masks has shape \(2, 48, 64\); expected \(48, 64, N\)"),
    (lambda d: {**d, "pred_masks": d["pred_masks"][:10]}, r"pred_masks has shape \(10, 64, 2\)"),
    (lambda d: {**d, "pred_class_ids": np.array([1])}, r"pred_class_ids has shape \(1,\) .*expected \(2,\) numbers"),
    (lambda d: {**d, "pred_scores": np.array(["a", "b"])}, r"pred_scores has shape \(2,\) and dtype <U1"),
    (lambda d: {**d, "pred_scores": np.array([np.nan, 0.3])}, r"pred_scores holds NaN or Inf"),
    (lambda d: {**d, "pred_class_ids": np.array([9, 6])}, r"pred_class_ids\[0\]=9 is not a NOCS class id"),
])
def test_detections_of_the_wrong_schema_name_the_file(tmp_path, change, message):
    prefix, _, mask = make_real_frame(tmp_path, np.random.default_rng(7))
    det_dir = tmp_path / "mrcnn"
    det_dir.mkdir()
    pm = np.stack([mask == 2, mask == 1], -1)
    det = {"pred_masks": pm, "pred_class_ids": np.array([1, 6]), "pred_scores": np.array([0.9, 0.4])}
    (det_dir / "results_test_scene_1_0000.pkl").write_bytes(pickle.dumps(change(det)))
    with pytest.raises(UserError, match=message):
        crop_frame(prefix, "real", detections=det_dir)


def test_mug_meta_of_the_wrong_schema_names_the_file(tmp_path):
    from rfmpose.data.readers import load_mug_meta

    path = tmp_path / "mug_meta.pkl"
    for content, message in [(b"not a pickle", "cannot read mug meta file"),
                             (pickle.dumps([1, 2]), "holds a list; expected a dict"),
                             (pickle.dumps({"mug_a": 3}), r"entry 'mug_a' is 3; expected \(T0 \(3,\), s0 > 0\)"),
                             (pickle.dumps({"mug_a": ([0, 0, 0], -1.0)}), "entry 'mug_a'")]:
        path.write_bytes(content)
        with pytest.raises(UserError, match=message):
            load_mug_meta(path)
    path.write_bytes(pickle.dumps({"mug_a": ([0.1, 0, 0], 1.25)}))
    T0, s0 = load_mug_meta(path)["mug_a"]
    assert T0.shape == (3,) and s0 == 1.25


def test_depth_and_mask_images_of_the_wrong_kind_name_the_file(tmp_path):
    from rfmpose.data.readers import read_mask

    rng = np.random.default_rng(8)
    cases = {
        "rgba.png": (rng.integers(0, 255, (H, W, 4)).astype(np.uint8), "has 4 channels"),
        "metres.tiff": (rng.random((H, W)).astype(np.float32), "has dtype float32"),
        "micrometres.tiff": (rng.integers(70000, 90000, (H, W)).astype(np.int32), "holds values from 7"),
    }
    for name, (arr, message) in cases.items():
        Image.fromarray(arr).save(tmp_path / name)
        with pytest.raises(UserError, match=f"depth image {tmp_path / name} {message}"):
            read_depth(tmp_path / name)
    # strict (rfmpose predict): a photo and an 8-bit image are refused, CAMERA25's encoding is not
    Image.fromarray(rng.integers(1, 255, (H, W, 3)).astype(np.uint8)).save(tmp_path / "photo.png")
    Image.fromarray(rng.integers(1, 255, (H, W)).astype(np.uint8)).save(tmp_path / "vis.png")
    assert read_depth(tmp_path / "photo.png").shape == (H, W)  # the data reader decodes it
    with pytest.raises(UserError, match="is a colour image"):
        read_depth(tmp_path / "photo.png", strict=True)
    with pytest.raises(UserError, match="is 8-bit"):
        read_depth(tmp_path / "vis.png", strict=True)
    prefix, depth, _ = make_camera_frame(tmp_path, rng)
    expect = depth.copy()
    expect[12, 12] = 0
    np.testing.assert_array_equal(read_depth(f"{prefix}_depth.png", strict=True), expect)
    Image.fromarray(np.full((H, W), 300, np.uint16)).save(tmp_path / "mask16.png")
    with pytest.raises(UserError, match="holds values up to 300; expected 8-bit instance ids"):
        read_mask(tmp_path / "mask16.png")
    Image.fromarray(np.zeros((H, W), np.uint8)).convert("LA").save(tmp_path / "la.png")
    with pytest.raises(UserError, match="has 2 channels"):
        read_mask(tmp_path / "la.png")


def test_depth_and_mask_of_different_sizes_name_both_files(tmp_path):
    prefix, depth, _ = make_real_frame(tmp_path, np.random.default_rng(9))
    Image.fromarray(depth[:40]).save(f"{prefix}_depth.png")
    with pytest.raises(UserError, match=r"0000_depth.png is \(40, 64\) but .*0000_mask.png is \(48, 64\)"):
        crop_frame(prefix, "real")
