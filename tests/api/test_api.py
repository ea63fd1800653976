"""The Python API: ``PoseEstimator.from_checkpoint(...).estimate(points, category)``."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from api_helpers import assert_rotation, cloud, save_module, tiny_fm

from rfmpose import PoseEstimator
from rfmpose.errors import UserError

SMALL = {"num_candidates": 8, "steps": 4}


def test_import_rfmpose_stays_cheap_and_exports_pose_estimator():
    code = ("import sys, rfmpose; assert 'torch' not in sys.modules, 'torch imported'; "
            "print(rfmpose.__version__); from rfmpose import PoseEstimator; print(PoseEstimator.__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == [__import__("rfmpose").__version__, "PoseEstimator"]


def test_two_line_api_fm(fm_ckpt):
    est = PoseEstimator.from_checkpoint(fm_ckpt, SMALL)
    pts = cloud(300, centre=(0.1, -0.05, 0.8))
    pose = est.estimate(pts, "mug")
    assert set(pose) == {"category", "R", "t", "inlier_fraction"}  # no size: the model does not predict one
    assert pose["category"] == "mug"
    assert_rotation(pose["R"])
    assert pose["t"].shape == (3,) and np.isfinite(pose["t"]).all()
    # τ = (t − centroid)/0.1 m is O(1): the translation lies near the observed centroid
    assert np.linalg.norm(pose["t"] - pts.mean(0)) < 0.2
    assert est.stage == "fm" and est.num_points == 512


def test_batch_of_different_sizes_keeps_input_order(fm_ckpt):
    est = PoseEstimator.from_checkpoint(fm_ckpt, SMALL)
    centres = [(0.0, 0.0, 0.5), (0.6, 0.2, 1.5), (-0.5, 0.3, 3.0)]
    clouds = [cloud(n, c, seed=i) for i, (n, c) in enumerate(zip((50, 700, 4000), centres))]
    out = est.estimate_batch(clouds, ["can", "laptop", "bowl"])
    assert [o["index"] for o in out] == [0, 1, 2]
    assert [o["category"] for o in out] == ["can", "laptop", "bowl"]
    for o, c in zip(out, centres):
        assert_rotation(o["R"])
        assert np.linalg.norm(o["t"] - np.asarray(c)) < 0.2
    # one (M, N, 3) array works as well as a list; one category name applies to all
    same = est.estimate_batch(np.stack([cloud(100, seed=s) for s in range(2)]), "camera")
    assert [o["category"] for o in same] == ["camera", "camera"]


def test_clouds_are_resampled_to_the_models_point_count(tmp_path):
    path = save_module(tiny_fm(), tmp_path / "n128.ckpt", "fm", num_points=128)
    est = PoseEstimator.from_checkpoint(path, SMALL)
    assert est.num_points == 128
    seen = []
    inner = est.model.estimate

    def spy(batch, *args, **kw):
        seen.append(tuple(batch["points"].shape))
        return inner(batch, *args, **kw)

    est.model.estimate = spy
    est.estimate_batch([cloud(60), cloud(3000, seed=1)], ["mug", "mug"])
    assert seen == [(2, 128, 3)]
    assert PoseEstimator.from_checkpoint(path, {**SMALL, "num_points": 64}).num_points == 64


def test_seeded_and_reproducible(fm_ckpt):
    pts = cloud(1000)
    a = PoseEstimator.from_checkpoint(fm_ckpt, SMALL).estimate(pts, "bottle", return_candidates=True)
    b = PoseEstimator.from_checkpoint(fm_ckpt, SMALL).estimate(pts, "bottle", return_candidates=True)
    c = PoseEstimator.from_checkpoint(fm_ckpt, SMALL, seed=1).estimate(pts, "bottle", return_candidates=True)
    assert np.array_equal(a["candidates_t"], b["candidates_t"]) and np.array_equal(a["R"], b["R"])
    assert not np.allclose(a["candidates_t"], c["candidates_t"])


def test_ppo_candidates_carry_critic_values(ppo_ckpt):
    est = PoseEstimator.from_checkpoint(ppo_ckpt, {"num_candidates": 6, "steps": 3})
    assert est.stage == "ppo"
    out = est.estimate_batch([cloud(200), cloud(80, seed=3)], ["camera", "mug"], return_candidates=True)
    for o in out:
        assert o["candidates_R"].shape == (6, 3, 3) and o["candidates_t"].shape == (6, 3)
        assert o["candidates_v_rot"].shape == (6,) and o["candidates_v_trans"].shape == (6,)
        for R in o["candidates_R"]:
            assert_rotation(R)
        assert_rotation(o["R"])
    # keep_ratio=1/6 keeps only the best V_trans candidate: t is exactly that candidate's (with
    # markley; the default mode takes the translation of the rotation's mode)
    top = PoseEstimator.from_checkpoint(ppo_ckpt, {"num_candidates": 6, "steps": 3, "keep_ratio": 1 / 6, "aggregator": "markley"})
    o = top.estimate(cloud(200), "camera", return_candidates=True)
    best = int(np.argmax(o["candidates_v_trans"]))
    assert np.allclose(o["t"], o["candidates_t"][best], atol=1e-6)


def test_fm_candidates_have_no_values(fm_ckpt):
    o = PoseEstimator.from_checkpoint(fm_ckpt, SMALL).estimate(cloud(100), "can", return_candidates=True)
    assert o["candidates_R"].shape == (8, 3, 3) and "candidates_v_rot" not in o


def _with_nan(i):
    c = [cloud(100), cloud(100, seed=1)]
    c[i][7, 2] = np.nan
    return c


@pytest.mark.parametrize("clouds, cats, message", [
    ([cloud(49)], ["mug"], r"object 0: 49 points; at least 50"),
    (_with_nan(1), ["mug", "can"], r"object 1: 1 of 100 points are NaN or Inf"),
    ([cloud(100), np.full((100, 3), np.inf)], ["mug", "can"], r"object 1: 100 of 100 points are NaN or Inf"),
    ([cloud(100)[:, :2]], ["mug"], r"object 0: shape \(100, 2\); expected \(N, 3\)"),
    ([cloud(100).reshape(-1)], ["mug"], r"object 0: shape \(300,\)"),
    ([cloud(100), cloud(100).astype(str)], ["mug", "mug"], r"object 1: dtype <U\d+ is not a real number"),
    ([cloud(100).astype(complex)], ["mug"], r"object 0: dtype complex128"),
    ([cloud(100), cloud(100)], ["mug", "plane"], r"object 1: unknown category 'plane'; expected one of: bottle"),
    ([cloud(100)], [3], r"object 0: category 3 is not a string"),
    ([cloud(100), cloud(100)], ["mug"], r"2 clouds but 1 categories"),
    ([], [], r"no objects given"),
    ([np.zeros((0, 3))], ["mug"], r"object 0: 0 points; at least 50"),
    ([cloud(100).astype(np.float64) * 1e39], ["mug"], r"object 0: coordinates up to 1\.\d+e\+39 do not fit in float32"),
    ([cloud(100)], None, r"categories: expected a category name or one name per cloud, got NoneType"),
    ([cloud(100)], 3, r"categories: .* got int"),
])
def test_bad_inputs_name_the_problem_and_the_object(fm_ckpt, clouds, cats, message):
    est = PoseEstimator.from_checkpoint(fm_ckpt, SMALL)
    with pytest.raises(UserError, match=message) as info:
        est.estimate_batch(clouds, cats)
    assert isinstance(info.value, ValueError)
    assert "\n" not in str(info.value)


def test_single_object_errors(fm_ckpt):
    est = PoseEstimator.from_checkpoint(fm_ckpt, SMALL)
    with pytest.raises(ValueError, match=r"^points: 10 points"):
        est.estimate(cloud(10), "mug")
    with pytest.raises(ValueError, match=r"^category: unknown category 'Mug'"):
        est.estimate(cloud(100), "Mug")
    with pytest.raises(ValueError, match=r"points: 3 of 100 points are NaN"):
        est.estimate(np.where(np.arange(100)[:, None] < 3, np.nan, cloud(100)), "mug")
    # a torch tensor is as good as an array
    assert_rotation(est.estimate(torch.from_numpy(cloud(100)), "mug")["R"])


def test_bundled_model_missing_says_how_to_pass_a_path(monkeypatch, tmp_path):
    import rfmpose.api as api

    monkeypatch.setattr(api, "DEFAULT_MODEL", tmp_path / "assets" / "default_model.ckpt")
    with pytest.raises(UserError, match=r"bundled default model is missing .*from_checkpoint\('RUN/"):
        PoseEstimator.from_checkpoint()


def test_bundled_model_is_loaded_without_a_path(monkeypatch, fm_ckpt):
    import rfmpose.api as api

    monkeypatch.setattr(api, "DEFAULT_MODEL", fm_ckpt)
    est = PoseEstimator.from_checkpoint(settings=SMALL)
    assert est.source == str(fm_ckpt)


def test_bad_checkpoints(tmp_path):
    missing = tmp_path / "nope.ckpt"
    corrupt = tmp_path / "corrupt.ckpt"
    corrupt.write_bytes(b"\x00not a checkpoint at all" * 10)
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, foreign)
    unknown_stage = tmp_path / "stage.ckpt"
    torch.save({"rfmpose": {"stage": "gan"}, "state_dict": {}}, unknown_stage)
    for path, msg in [(missing, "does not exist"), (corrupt, "cannot be read"),
                      (foreign, "not an rfmpose checkpoint"), (unknown_stage, "expected a stage fm, ppo or scorer checkpoint, got stage 'gan'")]:
        with pytest.raises(UserError, match=msg):
            PoseEstimator.from_checkpoint(path)


def test_bad_settings(fm_ckpt):
    with pytest.raises(UserError, match="keep_ratio=0"):
        PoseEstimator.from_checkpoint(fm_ckpt, {"keep_ratio": 0})
    with pytest.raises(UserError, match="device 'tpu9'"):
        PoseEstimator.from_checkpoint(fm_ckpt, device="tpu9")
    for settings, message in [({"num_candidates": "abc"}, "num_candidates='abc'; expected an integer >= 1"),
                              ({"steps": 2.5}, "steps=2.5"), ({"num_points": 0}, "num_points=0"),
                              ({"keep_ratio": "most"}, "keep_ratio='most'"), ({"cap": 3}, "unknown inference setting 'cap'")]:
        with pytest.raises(UserError, match=message):
            PoseEstimator.from_checkpoint(fm_ckpt, settings)
    with pytest.raises(UserError, match="seed=-1"):
        PoseEstimator.from_checkpoint(fm_ckpt, seed=-1)


def test_two_million_points_are_resampled_not_refused(fm_ckpt):
    """A huge cloud is subsampled to the model's point count (no copy of it goes to the model)."""
    est = PoseEstimator.from_checkpoint(fm_ckpt, SMALL)
    seen = []
    inner = est.model.estimate
    est.model.estimate = lambda batch, *args, **kw: seen.append(tuple(batch["points"].shape)) or inner(batch, *args, **kw)
    pose = est.estimate(cloud(2_000_000, centre=(0.1, 0.0, 0.9)), "laptop")
    assert seen == [(1, est.num_points, 3)]
    assert_rotation(pose["R"])
    assert np.linalg.norm(pose["t"] - np.array([0.1, 0.0, 0.9])) < 0.2


def test_a_non_finite_pose_from_the_model_is_refused(fm_ckpt):
    """Never a NaN pose passed off as a result: the object is named instead."""
    est = PoseEstimator.from_checkpoint(fm_ckpt, SMALL)
    inner = est.model.estimate

    def poisoned(batch, *args, **kw):
        out = inner(batch, *args, **kw)
        out["t"][1, 2] = float("nan")
        return out

    est.model.estimate = poisoned
    with pytest.raises(UserError, match=r"object 1: the model returned a non-finite pose .*metres"):
        est.estimate_batch([cloud(100), cloud(100, seed=1)], "mug")


@pytest.mark.parametrize("which", ["fm", "ppo"])
def test_a_cloud_gets_the_same_pose_alone_in_any_batch_and_order(fm_ckpt, ppo_ckpt, which):
    """The prior draws and the resampling of an object depend on the seed and its cloud only."""
    est = PoseEstimator.from_checkpoint(fm_ckpt if which == "fm" else ppo_ckpt, {**SMALL, "max_batch": 3})
    clouds = [cloud(200 + 40 * i, centre=(0.05 * i, 0.0, 0.7), seed=i) for i in range(5)]
    cats = ["mug", "camera", "bowl", "laptop", "can"]
    alone = [est.estimate(c, k) for c, k in zip(clouds, cats)]
    for order in ([0, 1, 2, 3, 4], [4, 3, 2, 1, 0], [2, 0, 4, 1, 3]):
        batch = est.estimate_batch([clouds[i] for i in order], [cats[i] for i in order])
        for pose, i in zip(batch, order):
            np.testing.assert_allclose(pose["R"], alone[i]["R"], atol=1e-5)
            np.testing.assert_allclose(pose["t"], alone[i]["t"], atol=1e-6)
    other_seed = PoseEstimator.from_checkpoint(fm_ckpt if which == "fm" else ppo_ckpt, SMALL, seed=1)
    assert not np.allclose(other_seed.estimate(clouds[0], cats[0])["t"], alone[0]["t"], atol=1e-6)


def test_implausible_clouds_are_refused(fm_ckpt):
    est = PoseEstimator.from_checkpoint(fm_ckpt, SMALL)
    good = cloud(300, centre=(0.0, 0.0, 0.8))
    line = np.zeros((300, 3), np.float32)
    line[:, 2] = np.linspace(0.7, 0.9, 300)
    cases = [
        ((good * 1000).astype(np.int64), "integer coordinates"),
        (good * 1000, "m from the camera"),  # millimetres as floats
        ((cloud(300, centre=(0.0, 0.0, 5.0), radius=2.0)), "spans"),
        (np.zeros((300, 3), np.float32), "are the same point"),
        (np.full((300, 3), 0.5, np.float32), "are the same point"),
        (line, "lie on one line"),
    ]
    for points, message in cases:
        with pytest.raises(UserError, match=message) as info:
            est.estimate(points, "mug")
        assert "\n" not in str(info.value)
    # a few stray points far behind the object (a mask that bleeds onto the wall) are not refused
    stray = good.copy()
    stray[:10, 2] += 4.0
    assert est.estimate(stray, "mug")["R"].shape == (3, 3)
    flat = good.copy()
    flat[:, 2] = 0.8  # a planar face is a surface
    assert est.estimate(flat, "mug")["R"].shape == (3, 3)


def test_a_k_beyond_memory_is_a_one_line_error_that_says_what_it_needs(fm_ckpt):
    est = PoseEstimator.from_checkpoint(fm_ckpt, {"num_candidates": 10**9, "steps": 2})
    with pytest.raises(UserError, match=r"not enough memory for K = 1000000000 candidates of 1 object\(s\) at once "
                                        r"\(one allocation of [\d.]+ GiB\); lower sampling.num_candidates") as info:
        est.estimate(cloud(100), "mug")
    assert "\n" not in str(info.value)
