"""Property tests of every shape family: NOCS frames, sizes, family selection, worlds."""

import hashlib
import json
import re

import numpy as np
import pytest

from rfmpose.categories import CATEGORIES
from rfmpose.data.meshes import make_mesh, make_shape_set
from rfmpose.data.shapes import FAMILIES, SELECTIONS, Family, family_names
from rfmpose.errors import UserError

SEEDS = range(8)
ALL = [(cat, name) for cat in CATEGORIES for name in FAMILIES[cat]]

#: Largest extent (metres) of any shape of a category, any family: real-product sizes.
MAX_EXTENT = {"bottle": 0.33, "bowl": 0.31, "camera": 0.36, "can": 0.18, "laptop": 0.45, "mug": 0.16}


@pytest.mark.parametrize(("cat", "family"), ALL)
def test_every_family_is_a_centred_valid_mesh_of_real_size(cat, family):
    for s in SEEDS:
        m = make_mesh(cat, s, family=family)
        assert m.family == family and m.category == cat
        assert np.isfinite(m.vertices).all()
        assert m.triangles.min() >= 0 and m.triangles.max() < len(m.vertices)
        assert len(m.part_ids) == len(m.triangles)
        centre = (m.vertices.max(0) + m.vertices.min(0)) / 2
        assert np.abs(centre).max() < 1e-9
        assert np.isclose(np.linalg.norm(m.nocs_size), 1.0)
        assert 0.03 < m.extent.max() < MAX_EXTENT[cat], (cat, family, s, m.extent)
        areas = np.linalg.norm(np.cross(*(m.vertices[m.triangles[:, k]] - m.vertices[m.triangles[:, 0]]
                                          for k in (1, 2))), axis=1)
        assert (areas > 0).mean() > 0.95  # few degenerate triangles


@pytest.mark.parametrize("family", list(FAMILIES["mug"]))
def test_every_mug_has_its_handle_along_plus_x_in_the_xy_plane(family):
    for s in SEEDS:
        m = make_mesh("mug", s, family=family)
        handle = np.unique(m.triangles[m.part_ids == 1])
        body = np.unique(m.triangles[m.part_ids == 0])
        hx, bx = m.vertices[handle, 0], m.vertices[body, 0]
        assert hx.max() > bx.max() + 0.012, (family, s)
        assert np.abs(m.vertices[handle, 2]).max() < 0.01
        assert m.vertices[:, 0].max() == pytest.approx(hx.max())
        # the body is round about its own axis: its z extent is its x extent
        assert abs((bx.max() - bx.min()) - np.ptp(m.vertices[body, 2])) < 1e-3


@pytest.mark.parametrize("family", list(FAMILIES["camera"]))
def test_every_camera_has_a_round_lens_at_its_front(family):
    for s in SEEDS:
        cam = make_mesh("camera", s, family=family)
        v = cam.vertices
        front = v[v[:, 2] > v[:, 2].max() - 1e-4]
        spread = front[:, :2].max(0) - front[:, :2].min(0)
        assert spread.max() < 0.8 * cam.extent[0], (family, s)
        assert abs(spread[0] - spread[1]) < 0.1 * spread.max()  # a disc
        assert cam.extent[0] > cam.extent[1]  # wider than tall


@pytest.mark.parametrize("family", list(FAMILIES["laptop"]))
def test_every_laptop_opens_behind_its_hinge_with_the_keyboard_up(family):
    for s in SEEDS:
        lap = make_mesh("laptop", s, family=family)
        assert 70 <= lap.params["opening_deg"] <= 135
        v = lap.vertices
        # the lid rises above the base at the back (−z): the highest points are behind the middle
        top = v[v[:, 1] > v[:, 1].max() - 0.01]
        assert top[:, 2].mean() < 0
        assert lap.extent[0] > 0.25 and lap.extent[1] > 0.1


@pytest.mark.parametrize("cat", ["bowl", "can"])
def test_round_categories_stay_round_about_y(cat):
    for family in FAMILIES[cat]:
        for s in SEEDS:
            e = make_mesh(cat, s, family=family).extent
            assert abs(e[0] - e[2]) < 0.002 * e.max() + 1e-4, (cat, family)


def test_selections_split_the_families():
    for cat in CATEGORIES:
        train, held, calib, every = (family_names(cat, s) for s in ("train", "heldout", "calibration", "all"))
        assert family_names(cat, "classic") == ["classic"]
        assert "classic" in train and held and calib
        assert not set(train) & set(held) and not set(train) & set(calib) and not set(held) & set(calib)
        assert sorted(train + held + calib) == sorted(every) == sorted(FAMILIES[cat])
        assert all(FAMILIES[cat][n].heldout for n in held) and not any(FAMILIES[cat][n].heldout for n in calib)
    # the training families of the bundled models' worlds, unchanged by the calibration-only ones
    assert {cat: family_names(cat, "train") for cat in CATEGORIES} == {
        "bottle": ["classic", "wine", "beer", "jug"], "bowl": ["classic", "salad", "footed"],
        "camera": ["classic", "dslr", "compact"], "can": ["classic", "drink", "tin"],
        "laptop": ["classic", "thin", "thick"], "mug": ["classic", "straight", "tapered"]}
    with pytest.raises(UserError, match="families='unseen'; expected one of classic, train"):
        family_names("mug", "unseen")
    assert SELECTIONS == ("classic", "train", "heldout", "calibration", "all", "none")
    assert family_names("mug", "none") == []
    with pytest.raises(ValueError, match="role 'secret'"):
        Family("x", lambda rng: None, "secret")


def test_selections_join_with_plus():
    for cat in CATEGORIES:
        train, calib = family_names(cat, "train"), family_names(cat, "calibration")
        assert family_names(cat, "train+calibration") == [n for n in FAMILIES[cat] if n in train + calib]
        assert family_names(cat, "calibration+train") == family_names(cat, "train+calibration")
        assert family_names(cat, "classic+heldout") == ["classic"] + family_names(cat, "heldout")
        assert family_names(cat, "all+heldout") == family_names(cat, "all")
    for bad in ("train+unseen", "train+none", "train+"):
        with pytest.raises(UserError, match=re.escape(f"families={bad!r}; expected one of") + ".* '\\+'-join"):
            family_names("mug", bad)


def test_classic_selection_draws_the_default_world_shapes_unchanged():
    # the digest of the default world's shapes (seed 0, 20 train and 6 test per category), as
    # every rfmpose before shape families drew them: the test split stays comparable
    digests = {}
    for split, count in (("train", 20), ("test", 6)):
        shapes = make_shape_set(0, split, count)
        digests[split] = hashlib.sha256(b"".join(m.vertices.tobytes() + m.triangles.tobytes()
                                                 for m in shapes.values())).hexdigest()[:16]
    assert digests == {"train": "d028593e867a9388", "test": "ee617c59e10f780b"}


def test_a_shape_set_cycles_through_the_selected_families():
    shapes = make_shape_set(3, "train", 10, "train")
    for cat in CATEGORIES:
        names = family_names(cat, "train")
        got = [m.family for n, m in sorted(shapes.items()) if m.category == cat]
        assert got == [names[i % len(names)] for i in range(10)]
    held = make_shape_set(3, "test", 4, "heldout")
    assert all(FAMILIES[m.category][m.family].heldout for m in held.values())


def test_world_records_its_families(tmp_path):
    from rfmpose.data.synth import generate_world

    tiny = dict(train_scenes=1, test_scenes=1, seq_count=0, frames_per_scene=1, test_frames_per_scene=1,
                train_shapes=2, test_shapes=2, progress=False)
    info = json.loads((generate_world(tmp_path / "h", families="heldout", **tiny) / "world.json").read_text())
    assert info["params"]["families"] == "heldout"
    assert {s["family"] for s in info["shapes"].values()} <= {n for c in CATEGORIES
                                                                for n, f in FAMILIES[c].items() if f.heldout}
    plain = json.loads((generate_world(tmp_path / "c", **tiny) / "world.json").read_text())
    assert "families" not in plain["params"]  # classic worlds keep the world.json they had
    with pytest.raises(UserError, match="families='mugs'"):
        generate_world(tmp_path / "x", families="mugs", **tiny)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("family", ["dslr", "mirrorless"])
def test_cameras_with_a_grip_have_it_on_the_users_right_hand_side(family):
    # held from behind, looking along +z (the lens), the right hand is on −x: the grip stands
    # out in front of the body there, and not at the +x end
    for s in SEEDS:
        v = make_mesh("camera", s, family=family).vertices
        width = np.ptp(v[:, 0])
        grip_end = v[v[:, 0] < v[:, 0].min() + 0.03 * width]
        other_end = v[v[:, 0] > v[:, 0].max() - 0.03 * width]
        assert grip_end[:, 2].max() > other_end[:, 2].max() + 0.005, (family, s)
