"""Hand-made fixtures in the real CAMERA25 (3-channel depth) and REAL275 layouts."""

import pickle
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rfmpose.data.nocs import (
    CAMERA_INTRINSICS, REAL_INTRINSICS, ObjectDataset, build_cropset, crop_frame, read_depth,
)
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
