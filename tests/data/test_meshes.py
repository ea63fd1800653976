import numpy as np
import pytest

from rfmpose.categories import CATEGORIES
from rfmpose.data.meshes import SIZE_RANGES, make_mesh, make_shape_set

SEEDS = range(12)


@pytest.mark.parametrize("cat", CATEGORIES)
def test_bbox_centred_at_origin(cat):
    for s in SEEDS:
        m = make_mesh(cat, s)
        centre = (m.vertices.max(0) + m.vertices.min(0)) / 2
        assert np.abs(centre).max() < 1e-9
        assert np.isclose(np.linalg.norm(m.nocs_size), 1.0)
        assert m.triangles.min() >= 0 and m.triangles.max() < len(m.vertices)


def _measure(m):
    e = m.extent
    if m.category == "mug":  # body diameter: the extent along z (the handle is along +x)
        return {"width": e[2]}
    if m.category == "laptop":
        return {"width": e[0]}
    if m.category == "camera":
        return {"width": e[0]}
    if m.category == "bottle":
        return {"height": e[1]}
    if m.category == "bowl":
        return {"width": e[0]}
    return {"width": e[0], "height": e[1]}


@pytest.mark.parametrize("cat", CATEGORIES)
def test_sizes_in_stated_ranges(cat):
    for s in SEEDS:
        m = make_mesh(cat, s)
        for key, value in _measure(m).items():
            lo, hi = SIZE_RANGES[cat][key]
            # the camera's grip sticks out up to ~3 %; everything else is exact
            slack = 1.05 if cat == "camera" else 1.0 + 1e-6
            assert lo * 0.999 <= value <= hi * slack, (cat, s, key, value)


def test_symmetric_categories_are_round_about_y():
    for cat in ("bottle", "bowl", "can"):
        for s in SEEDS:
            e = make_mesh(cat, s).extent
            assert abs(e[0] - e[2]) < 0.002 * e.max() + 1e-4
            assert e[1] > 0


def test_mug_handle_along_plus_x():
    for s in SEEDS:
        m = make_mesh("mug", s)
        handle = np.unique(m.triangles[m.part_ids == 1])
        body = np.unique(m.triangles[m.part_ids == 0])
        assert len(handle) and len(body)
        hx, bx = m.vertices[handle, 0], m.vertices[body, 0]
        assert hx.max() > bx.max() + 0.015  # sticks out on +x
        assert np.abs(m.vertices[handle, 2]).max() < 0.01  # in the xy plane
        assert m.vertices[:, 0].max() == pytest.approx(hx.max())
        # the body's axis (its x-centre) lies on the −x side of the bbox centre
        assert (bx.max() + bx.min()) / 2 < -0.005


def test_laptop_opening_angle_and_camera_lens():
    for s in SEEDS:
        lap = make_mesh("laptop", s)
        assert 70 <= lap.params["opening_deg"] <= 130
        cam = make_mesh("camera", s)
        # the frontmost part (+z, the view axis) is the round lens barrel, not the body
        v = cam.vertices
        front = v[v[:, 2] > v[:, 2].max() - 1e-4]
        spread = front[:, :2].max(0) - front[:, :2].min(0)
        assert spread.max() < 0.8 * cam.params["width"]
        assert abs(spread[0] - spread[1]) < 0.1 * spread.max()  # a disc


def test_variety_determinism_and_disjoint_splits():
    a, b = make_mesh("bottle", 1), make_mesh("bottle", 2)
    assert a.params != b.params
    np.testing.assert_array_equal(make_mesh("bottle", 1).vertices, a.vertices)
    train, test = make_shape_set(0, "train", 3), make_shape_set(0, "test", 3)
    assert not set(train) & set(test)
    tr = {tuple(m.params.values()) for m in train.values()}
    te = {tuple(m.params.values()) for m in test.values()}
    assert not tr & te
