"""The streaming API: frames fed one at a time give ``rfmpose track``'s poses; per-frame cameras,
unknown ids, empty masks and wrong units; confidence and re-initialisation on it."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from rfmpose import PoseEstimator, Tracker
from rfmpose.api import InputError
from rfmpose.categories import CATEGORIES
from rfmpose.data.readers import read_depth, read_mask, read_meta
from rfmpose.data.sequences import FrameSource
from rfmpose.inference.confidence import FEATURES, Calibrator
from rfmpose.tracking import TRACK_FILE, TrackSettings, track_sequence

NUM_POINTS = 64  # of this file's estimator and of the frame source it is compared with

FAST = {"num_candidates": 3, "steps": 3, "num_points": NUM_POINTS}


def _stream(seq_dir):
    """(depth in mm, instance map, id → category, camera) per frame, as a robot's loop has them."""
    source = FrameSource(seq_dir)
    out = []
    for prefix in source.prefixes:
        meta = read_meta(f"{prefix}_meta.txt")
        cats = {inst: CATEGORIES[cls - 1] for inst, cls, _ in meta if 1 <= cls <= len(CATEGORIES)}
        out.append((read_depth(f"{prefix}_depth.png"), read_mask(f"{prefix}_mask.png"), cats,
                    source.frame_intrinsics(prefix)))
    return out


def _tracker(fm, **settings):
    return Tracker(PoseEstimator(fm, FAST, seed=0), {"num_candidates": 3, "steps": 2, **settings})


def test_the_stream_gives_the_poses_of_rfmpose_track(fm, seq_dir, tmp_path):
    tracker = _tracker(fm)
    streamed = [tracker.update(*frame, depth_unit="mm") for frame in _stream(seq_dir)]
    est = PoseEstimator(fm, FAST, seed=0)
    settings = TrackSettings(init="detect", num_candidates=3, steps=2, detect=est.settings)
    track_sequence(fm, FrameSource(seq_dir, num_points=NUM_POINTS), tmp_path, settings, networks=est.networks)
    lines = [json.loads(x) for x in (tmp_path / TRACK_FILE).read_text().splitlines()]
    assert len(streamed) == len({r["frame"] for r in lines}) >= 3
    for rec in lines:
        if rec["status"] == "lost":
            continue
        obj = streamed[rec["frame"]][rec["instance_id"]]
        assert obj.state == ("tracked" if rec["status"] == "track" else "new")
        np.testing.assert_allclose(obj.R, rec["R"], atol=1e-6)
        np.testing.assert_allclose(obj.t, rec["t"], atol=1e-6)
    assert {o.state for o in streamed[0].values()} == {"new"}
    assert {o.state for o in streamed[-1].values()} <= {"tracked", "lost"}
    assert tracker.fps > 0


def test_a_camera_that_changes_between_frames(fm, seq_dir):
    depth, mask, cats, camera = _stream(seq_dir)[0]
    a = _tracker(fm).update(depth, mask, cats, camera)
    zoomed = replace(camera, fx=camera.fx * 1.5, fy=camera.fy * 1.5)
    tracker = _tracker(fm)
    tracker.update(depth, mask, cats, camera)
    b = tracker.update(depth, mask, cats, [zoomed.fx, zoomed.fy, zoomed.cx, zoomed.cy])
    inst = next(iter(a))
    # A longer focal length puts the same pixels at the same depth nearer the optical axis.
    assert np.linalg.norm(b[inst].t[:2]) < np.linalg.norm(a[inst].t[:2])


def test_ids_without_a_category_are_ignored_and_an_empty_mask_is_lost(fm, seq_dir):
    frames = _stream(seq_dir)
    depth, mask, cats, camera = frames[0]
    first, second = sorted(cats)[:2]
    tracker = _tracker(fm)
    seen = tracker.update(depth, mask, {first: cats[first], second: cats[second]}, camera)
    assert set(seen) == {first, second}
    depth, mask, _, camera = frames[1]
    emptied = np.where(mask == second, 0, mask)
    later = tracker.update(depth, emptied, {first: cats[first], second: cats[second]}, camera)
    assert later[first].state == "tracked" and later[second].state == "lost"
    np.testing.assert_array_equal(later[second].R, seen[second].R)  # a lost instance keeps its last pose
    back = tracker.update(*frames[2][:2], {first: cats[first], second: cats[second]}, frames[2][3])
    assert back[second].state == "reinitialised"


@pytest.mark.parametrize("case, match", [
    ("metres", "check the depth's unit"),
    ("unit", "depth_unit 'inch'"),
    ("category", r"categories\[\d+\]"),
    ("shape", "instance map of shape"),
    ("missing", "expected an \\(H, W\\) array"),
    ("camera", "intrinsics"),
])
def test_bad_frames_are_one_line_errors_and_change_nothing(fm, seq_dir, case, match):
    depth, mask, cats, camera = _stream(seq_dir)[0]
    tracker = _tracker(fm)
    tracker.update(depth, mask, cats, camera)
    state = dict(tracker.state.states)
    args = {"depth": depth, "masks": mask, "categories": cats, "intrinsics": camera, "depth_unit": "mm"}
    if case == "metres":
        args["depth"] = depth.astype(np.float32) / 1000.0  # metres given as if millimetres
    elif case == "unit":
        args["depth_unit"] = "inch"
    elif case == "category":
        args["categories"] = {**cats, next(iter(cats)): "teapot"}
    elif case == "shape":
        args["masks"] = mask[:-4]
    elif case == "missing":
        args["depth"] = None
    else:
        args["intrinsics"] = [0, 0, 1, 1]
    with pytest.raises(InputError, match=match) as info:
        tracker.update(**args)
    assert "\n" not in str(info.value)
    assert tracker.frames == 1 and tracker.state.states == state


def test_a_depth_in_metres_with_its_unit_gives_the_same_poses(fm, seq_dir):
    depth, mask, cats, camera = _stream(seq_dir)[0]
    mm = _tracker(fm).update(depth, mask, cats, camera, depth_unit="mm")
    m = _tracker(fm).update(depth.astype(np.float64) / 1000.0, mask, cats, camera, depth_unit="m")
    for inst in mm:
        np.testing.assert_allclose(m[inst].t, mm[inst].t, atol=1e-5)


def _calibrated(fm, bias):
    cal = Calibrator(mean=(0.0,) * len(FEATURES), std=(1.0,) * len(FEATURES),
                     weights=(0.0,) * (len(FEATURES) + 2 * len(CATEGORIES)), bias=bias)
    fm.confidence = cal
    return fm


def test_confidence_and_the_re_initialisation_it_triggers(fm, seq_dir):
    frames = _stream(seq_dir)[:3]
    try:
        plain = _tracker(fm).update(*frames[0])
        assert all(o.confidence is None for o in plain.values())
        sure = _tracker(_calibrated(fm, 4.0), reinit_confidence=0.5)  # the model is shared: one at a time
        for frame in frames:
            confident = sure.update(*frame)
        live = [o for o in confident.values() if o.state != "lost"]
        assert live and all(o.confidence == pytest.approx(1 / (1 + np.exp(-4.0)), abs=1e-4) for o in live)
        assert {o.state for o in live} == {"tracked"}
        doubtful = _tracker(_calibrated(fm, -4.0), reinit_confidence=0.5)
        for frame in frames:
            unsure = doubtful.update(*frame)
        assert {o.state for o in unsure.values() if o.state != "lost"} == {"reinitialised"}
    finally:
        fm.confidence = None
    with pytest.raises(InputError, match="init='detect'"):
        _tracker(fm, init="gt_noise")


def test_the_summary_rates_the_confidences_of_the_scored_lines():
    from rfmpose.tracking import format_summary, summarize

    lines = [{"scored": True, "category": "mug", "rot_err": err, "trans_err": 1.0, "confidence": conf}
             for err, conf in [(1.0, 0.9), (2.0, 0.8), (30.0, 0.1), (40.0, 0.2)]]
    summary = summarize(lines, {"frames": 4, "network_frames": 4, "network_s": 1.0, "data_s": 1.0, "wall_s": 2.0})
    assert summary["confidence"]["auroc"] == 1.0 and summary["confidence"]["count"] == 4
    assert summary["confidence"]["ece"] == pytest.approx((0.1 + 0.2 + 0.1 + 0.2) / 4)
    assert "confidence  ECE 0.150  AUROC 1.000" in format_summary(summary)
    del lines[0]["confidence"]
    assert "confidence" not in summarize(lines, {"frames": 4})
