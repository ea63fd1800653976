"""Rendering and reading the synthetic world: geometry, masks, poses, determinism, atomicity."""

import json

import numpy as np
import open3d as o3d
import pytest

from rfmpose.data import synth
from rfmpose.data.meshes import make_shape_set
from rfmpose.data.camera import REAL_INTRINSICS, backproject
from rfmpose.data.crops import build_cropset, crop_frame
from rfmpose.data.dataset import ObjectDataset
from rfmpose.data.frames import list_frames
from rfmpose.data.readers import read_depth, read_label, read_mask, read_meta
from rfmpose.data.render import render, sample_camera
from rfmpose.data.synth import build_scene, generate_world, load_model


def _distance_to_mesh(mesh, points_obj):
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                     o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return rc.compute_distance(o3d.core.Tensor(points_obj.astype(np.float32))).numpy()


def test_cloud_lies_on_mesh_under_gt_pose(tiny_world):
    checked = 0
    for prefix in list_frames(tiny_world / "test") + list_frames(tiny_world / "train")[:2]:
        crops, _ = crop_frame(prefix, "synth")
        for c in crops:
            mesh = load_model(tiny_world, c["model"])
            p_obj = (c["points"] - c["t"]) @ c["R"]  # Rᵀ (p − t), row vectors
            d = _distance_to_mesh(mesh, p_obj)
            assert np.median(d) < 0.003, (prefix, c["model"], np.median(d))
            assert np.percentile(d, 90) < 0.006
            # the label's size is the mesh's metric box
            np.testing.assert_allclose(c["size"], mesh.extent, atol=1e-5)
            checked += 1
    assert checked >= 8


def test_noise_free_depth_is_exact_and_wrong_pose_is_far():
    rng = np.random.default_rng(3)
    scene = build_scene(rng, make_shape_set(5, "train", 1), (3, 3), (1, 1))
    R_cw, t_cw = sample_camera(rng, distance=(0.6, 0.6))
    r = render(scene, R_cw, t_cw, REAL_INTRINSICS, rng, noise=False)
    depth = r.depth
    for o in scene.objects:
        sel = r.mask == o.inst_id
        if sel.sum() < 100:
            continue
        pts = backproject(depth, sel, REAL_INTRINSICS)
        R, t = R_cw @ o.R, R_cw @ o.t + t_cw
        d = _distance_to_mesh(o.mesh, (pts - t) @ R)
        assert np.median(d) < 0.0008  # only the 1 mm quantisation
        shifted = _distance_to_mesh(o.mesh, (pts - t + np.array([0, 0, 0.05])) @ R)  # 5 cm deeper
        assert np.median(shifted) > 0.003  # the check can fail


def test_masks_match_instances(tiny_world):
    for prefix in list_frames(tiny_world / "train") + list_frames(tiny_world / "seq"):
        mask = read_mask(f"{prefix}_mask.png")
        label = read_label(f"{prefix}_label.json")
        meta = read_meta(f"{prefix}_meta.txt")
        ids = set(np.unique(mask).tolist()) - {255}
        assert ids == set(label["instance_ids"])  # every labelled instance is in the mask
        meta_ids = {i: (c, m) for i, c, m in meta}
        assert ids <= set(meta_ids)
        for j, inst in enumerate(label["instance_ids"]):
            assert meta_ids[inst] == (label["class_ids"][j], label["model_list"][j])
            ys, xs = np.nonzero(mask == inst)
            assert list(label["bboxes"][j]) == [ys.min(), xs.min(), ys.max() + 1, xs.max() + 1]
            # a rotation and a translation in front of the camera, in the working range
            R, t = label["rotations"][j], label["translations"][j]
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0
            assert 0.2 < t[2] < 1.6
        depth = read_depth(f"{prefix}_depth.png")
        assert depth.dtype == np.uint16 and depth.shape == (480, 640)
        valid = depth[mask != 255]
        assert (valid > 0).mean() > 0.8  # dropped pixels stay a minority


def test_reader_returns_writer_poses(tiny_world, tmp_path):
    cs = build_cropset(tiny_world / "train", cache_dir=tmp_path, progress=False)
    ds = ObjectDataset(cs, num_points=128)
    by_key = {(str(cs.fields["frame_id"][i]), int(cs.fields["instance_id"][i])): i for i in range(len(cs))}
    n = 0
    for prefix in list_frames(tiny_world / "train"):
        lab = read_label(f"{prefix}_label.json")
        fid = f"synth/train/{prefix.parent.name}/{prefix.name}"
        for j, inst in enumerate(lab["instance_ids"]):
            if (fid, inst) not in by_key:
                continue
            s = ds[by_key[(fid, inst)]]
            np.testing.assert_array_equal(s["R"].numpy(), lab["rotations"][j])
            np.testing.assert_array_equal(s["t"].numpy(), lab["translations"][j])
            np.testing.assert_allclose(s["size"].numpy(), lab["size"][j] * lab["scales"][j], rtol=1e-6)
            assert float(s["scale"]) == pytest.approx(float(lab["scales"][j]))
            assert int(s["category"]) == lab["class_ids"][j] - 1
            assert bool(s["handle_visible"]) == bool(lab["handle_visibility"][j])
            assert s["points"].shape == (128, 3)
            n += 1
    assert n == len(cs) > 0
    assert (read_label(f"{list_frames(tiny_world / 'seq')[0]}_label.json")["model_list"])


def test_train_and_test_instances_disjoint(tiny_world):
    def models(split):
        return {m for p in (tiny_world / split).glob("*/*_label.json")
                for m in json.loads(p.read_text())["model_list"]}

    train, test = models("train"), models("test") | models("seq")
    assert train and test and not train & test


WORLD = dict(train_scenes=1, test_scenes=1, seq_count=0, seq_frames=0, frames_per_scene=1,
             test_frames_per_scene=1, train_shapes=1, test_shapes=1, objects_per_scene=(3, 3),
             progress=False)


def test_determinism_by_seed(tmp_path):
    a = generate_world(tmp_path / "a", seed=4, **WORLD)
    b = generate_world(tmp_path / "b", seed=4, **WORLD)
    c = generate_world(tmp_path / "c", seed=5, **WORLD)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert any(str(f).endswith("_label.json") for f in files)
    assert not any(str(f).endswith(".pkl") for f in files)  # no pickles: a world folder runs no code
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    lab = "train/scene_1/0000_label.json"
    assert (a / lab).read_bytes() != (c / lab).read_bytes()


def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch):
    calls = []

    def boom(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    real = synth.write_frame
    monkeypatch.setattr(synth, "write_frame", boom)
    with pytest.raises(KeyboardInterrupt):
        generate_world(tmp_path / "w", seed=0, **WORLD)
    assert list(tmp_path.iterdir()) == []


def test_existing_world_is_not_overwritten(tmp_path):
    from rfmpose.errors import UserError

    (tmp_path / "w").mkdir()
    with pytest.raises(UserError, match="exists"):
        generate_world(tmp_path / "w", **WORLD)


def test_seen_test_split_renders_new_views_of_the_train_shapes(tmp_path):
    import json

    from rfmpose.data.datamodules import SynthDataModule

    plain = generate_world(tmp_path / "plain", seed=4, **WORLD)
    seen = generate_world(tmp_path / "seen", seed=4, seen_test_scenes=2, **WORLD)

    def models(root, split):
        return {m for p in (root / split).glob("*/*_label.json") for m in json.loads(p.read_text())["model_list"]}

    shapes = json.loads((seen / "world.json").read_text())["shapes"]
    train_shapes = {name for name, m in shapes.items() if m["split"] == "train"}
    assert models(seen, "test_seen") and models(seen, "test_seen") <= train_shapes
    # the other splits are the same world, byte for byte
    for f in sorted(p.relative_to(plain) for split in ("train", "test", "obj_models")
                    for p in (plain / split).rglob("*") if p.is_file()):
        assert (plain / f).read_bytes() == (seen / f).read_bytes(), f
    assert (seen / "test_seen" / "scene_1").is_dir() and not (plain / "test_seen").exists()
    # a world without the split keeps its world.json keys
    info = json.loads((plain / "world.json").read_text())
    assert "seen_test_scenes" not in info["params"] and "test_seen" not in info["frames"]
    assert json.loads((seen / "world.json").read_text())["frames"]["test_seen"] == 2
    dm = SynthDataModule(root=str(seen), num_points=64, batch_size=2, test_split="test_seen", min_points=10)
    dm.setup("test")
    assert len(dm.test_set) > 0
