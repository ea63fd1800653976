"""A world from the user's own meshes (``data.world.meshes``): reading, units, errors."""

import json

import numpy as np
import pytest

from rfmpose.data.meshes import make_mesh
from rfmpose.data.synth import generate_world
from rfmpose.data.user_meshes import read_mesh
from rfmpose.errors import UserError

TINY = dict(train_scenes=2, test_scenes=1, seq_count=0, frames_per_scene=1, test_frames_per_scene=1,
            train_shapes=1, test_shapes=1, progress=False)


def write_mesh(path, vertices, triangles):
    import open3d as o3d

    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    assert o3d.io.write_triangle_mesh(str(path), mesh)


@pytest.fixture
def user_dir(tmp_path):
    """A mug (.obj, in cm, moved off its centre) and a camera (.ply, in cm), with a material file."""
    root = tmp_path / "meshes"
    mug, cam = make_mesh("mug", 3, family="barrel"), make_mesh("camera", 4, family="dslr")
    write_mesh(root / "mug" / "my_mug.obj", (mug.vertices + 0.05) * 100, mug.triangles)
    write_mesh(root / "camera" / "cam.ply", cam.vertices * 100, cam.triangles)
    (root / "mug" / "my_mug.mtl").write_text("newmtl a\n")
    return root, mug, cam


def test_a_world_of_only_the_users_meshes_renders_and_labels_them(tmp_path, user_dir):
    root, mug, cam = user_dir
    world = generate_world(tmp_path / "w", families="none", meshes=root, mesh_units="cm", **TINY)
    info = json.loads((world / "world.json").read_text())
    assert info["params"]["meshes"] == str(root) and info["params"]["mesh_units"] == "cm"
    shapes = info["shapes"]
    assert set(shapes) == {"camera_train_user000", "mug_train_user000", "camera_test_user000", "mug_test_user000"}
    assert shapes["mug_train_user000"]["family"] == "user"
    assert shapes["mug_train_user000"]["params"]["source"] == "mug/my_mug.obj"
    # metres, re-centred: the same box as the procedural mug it was written from
    assert shapes["mug_test_user000"]["scale"] == pytest.approx(mug.scale, rel=1e-5)
    labels = [json.loads(p.read_text()) for p in world.glob("*/scene_*/*_label.json")]
    classes = {int(c) for lab in labels for c in lab["class_ids"]}
    assert classes <= {3, 6} and classes  # camera and mug only
    mugs = [h for lab in labels for c, h in zip(lab["class_ids"], lab["handle_visibility"]) if c == 6]
    assert mugs  # the handle found on +x lets the renderer decide its visibility


def test_user_meshes_mix_with_the_procedural_shapes(tmp_path, user_dir):
    root, *_ = user_dir
    world = generate_world(tmp_path / "w", meshes=root, mesh_units="cm", mesh_splits="train", **TINY)
    shapes = json.loads((world / "world.json").read_text())["shapes"]
    assert "mug_train_user000" in shapes and "mug_test_user000" not in shapes
    assert "mug_train_000" in shapes and "bottle_test_000" in shapes


def test_the_mug_handle_is_the_part_beyond_the_body_on_plus_x(tmp_path, user_dir):
    root, mug, _ = user_dir
    read = read_mesh(root / "mug" / "my_mug.obj", "mug", "cm", "m")
    handle = read.vertices[np.unique(read.triangles[read.part_ids == 1])]
    true_handle = mug.vertices[np.unique(mug.triangles[mug.part_ids == 1])]
    assert handle[:, 0].min() >= true_handle[:, 0].min() - 1e-6
    assert 0.3 < (read.part_ids == 1).sum() / (mug.part_ids == 1).sum() <= 1.0


def test_bad_mesh_folders_and_files_get_one_line_errors_naming_them(tmp_path, user_dir):
    root, mug, _ = user_dir
    with pytest.raises(UserError, match="no such folder"):
        generate_world(tmp_path / "a", meshes=tmp_path / "nowhere", **TINY)
    with pytest.raises(UserError, match=r"camera/cam.ply: largest extent 27.* m with mesh_units=m; expected 0.02"):
        generate_world(tmp_path / "b", meshes=root, mesh_units="m", **TINY)  # it is in cm
    (root / "mugs").mkdir()
    with pytest.raises(UserError, match=r"mugs: not a category folder; expected folders named bottle"):
        generate_world(tmp_path / "c", meshes=root, mesh_units="cm", **TINY)
    (root / "mugs").rmdir()
    (root / "bowl").mkdir()
    (root / "bowl" / "empty.obj").write_text("# nothing\n")
    with pytest.raises(UserError, match=r"bowl/empty.obj: no triangles read"):
        generate_world(tmp_path / "d", meshes=root, mesh_units="cm", **TINY)
    flat = np.array([[0, 0, 0], [10, 0, 0], [0, 0, 10], [10, 0, 10]], float)
    write_mesh(root / "bowl" / "empty.obj", flat, np.array([[0, 1, 2], [1, 3, 2], [0, 2, 1], [1, 2, 3]]))
    with pytest.raises(UserError, match=r"bowl/empty.obj: flat"):
        generate_world(tmp_path / "e", meshes=root, mesh_units="cm", **TINY)
    (root / "bowl" / "empty.obj").unlink()
    turned = mug.vertices @ np.diag([-1.0, 1.0, -1.0])  # the handle along −x
    write_mesh(root / "mug" / "my_mug.obj", turned * 100, mug.triangles)
    with pytest.raises(UserError, match=r"my_mug.obj: a mug with nothing beyond its body on \+x"):
        generate_world(tmp_path / "f", meshes=root, mesh_units="cm", **TINY)
    with pytest.raises(UserError, match="mesh_units='inch'"):
        generate_world(tmp_path / "g", meshes=root, mesh_units="inch", **TINY)
    with pytest.raises(UserError, match="families=none draws no procedural shapes"):
        generate_world(tmp_path / "h", families="none", **TINY)
    assert not any((tmp_path / k).exists() for k in "abcdefgh")
