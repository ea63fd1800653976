"""What the viewer reads from run folders (no viser, no browser): the candidates file of eval and
predict, eval / predict / track runs as scene descriptions, modes, the failure ordering."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from viewer_helpers import K
from rfmpose.inference.settings import InferenceSettings

DEFAULT_KEEP_RATIO = InferenceSettings().keep_ratio
from rfmpose.viewer.app import ordered_objects
from rfmpose.viewer.candidates import read_candidates
from rfmpose.viewer.loading import ObjectView, Pose, candidate_modes
from rfmpose.viewer.runs import load_run
from rfmpose.viewer.tracks import _paths_and_events, frame_objects


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_eval_writes_the_candidates_the_ranker_kept(eval_run):
    records = _lines(eval_run / "predictions.jsonl")
    cands = read_candidates(eval_run / "candidates.npz")
    assert cands.info["score"] == "box_fit" and cands.info["num_candidates"] == K
    assert len(cands.candidates) == len(cands.clouds) == len(records) > 0
    kept = math.ceil(DEFAULT_KEEP_RATIO * K)
    for c, cloud in zip(cands.candidates, cands.clouds):
        assert c.R.shape == (K, 3, 3) and c.t.shape == (K, 3) and cloud.shape == (64, 3)
        assert np.allclose(c.R @ c.R.transpose(0, 2, 1), np.eye(3), atol=1e-4)
        assert c.keep_rot.sum() == c.keep_trans.sum() == kept
        # Box-fit ranks rotation and translation alike: the kept ones are the best scored.
        assert c.score_rot is not None and c.score_rot[c.keep_rot].min() >= c.score_rot[~c.keep_rot].max()


def test_an_eval_run_reads_into_frames_of_objects(eval_run):
    records = _lines(eval_run / "predictions.jsonl")
    view = load_run(eval_run)
    assert view.kind == "eval" and view.score_kind == "box_fit" and view.keep_ratio == DEFAULT_KEEP_RATIO
    assert [f.frame_id for f in view.frames] == list(dict.fromkeys(r["frame_id"] for r in records))
    objects = view.objects()
    assert [o.index for o in sorted(objects, key=lambda o: o.index)] == list(range(len(records)))
    for obj in objects:
        rec = records[obj.index]
        assert obj.rot_err == rec["rot_err_deg"] and obj.trans_err == rec["trans_err_cm"]
        assert np.allclose(obj.truth.t, rec["t_gt"]) and np.allclose(obj.estimate.R, rec["R_pred"])
        assert obj.candidates is not None and obj.cloud is not None
    assert not view.notes
    cloud = view.frame_cloud(0)  # the tiny world's depth image, found under data.root
    assert cloud.points.shape[1] == 3 and 1000 < len(cloud.points) and cloud.colors is None
    assert np.all(cloud.points[:, 2] > 0)


def test_a_predict_output_reads_with_its_candidates(predict_output):
    view = load_run(predict_output)
    assert view.kind == "predict" and len(view.frames) == 1
    objects = view.objects()
    assert [o.category for o in objects] == ["mug", "bowl"]
    assert all(o.truth is None and o.rot_err is None and o.candidates.R.shape == (K, 3, 3) for o in objects)
    assert objects[0].cloud.shape == (300, 3)
    # the default ranker of a stage-1 model with a size head keeps the ρ best box fits
    assert view.score_kind == "box_fit" and view.keep_ratio == pytest.approx(DEFAULT_KEEP_RATIO)
    assert all(int(o.candidates.keep_rot.sum()) == math.ceil(DEFAULT_KEEP_RATIO * K) for o in objects)


def test_a_track_run_reads_frames_paths_and_running_accuracy(track_run):
    lines = _lines(track_run / "track.jsonl")
    view = load_run(track_run)
    assert view.kind == "track" and len(view.frames) == 6
    track = view.track
    assert set(track.keys) == {r["instance"] for r in lines}
    for key, (frames, positions) in track.paths.items():
        mine = [r for r in lines if r["instance"] == key and r["status"] != "lost"]
        assert list(frames) == [r["frame"] for r in mine] and np.allclose(positions, [r["t"] for r in mine])
    scored = [r for r in lines if r["scored"]]
    assert track.running[-1, 0] == len(scored)
    hits = np.mean([(r["rot_err"] <= 5) and (r["trans_err"] <= 5) for r in scored])
    assert track.running[-1, 1] == pytest.approx(hits)
    assert track.running[-1, 2] == pytest.approx(np.mean([r["rot_err"] for r in scored]))
    objects = frame_objects(view, 1)
    assert len(objects) == len([r for r in lines if r["frame"] == 1])
    assert all(o.truth is not None and o.cloud is not None and len(o.cloud) > 0 for o in objects)
    assert frame_objects(view, 1) is objects  # read once


def test_lost_and_reinitialised_instances_become_markers():
    def line(frame, status, reinit=False):
        return {"frame": frame, "instance": "mug", "status": status, "reinit": reinit, "t": [0.0, 0.0, frame]}

    lines = [line(0, "init"), line(1, "track"), line(2, "lost"), line(3, "lost"), line(4, "init", True),
             line(5, "track")]
    paths, events = _paths_and_events(lines)
    assert list(paths["mug"][0]) == [0, 1, 4, 5]
    assert [(f, kind) for f, _, kind, _ in events] == [(2, "lost"), (4, "reinit")]


def test_candidate_modes_find_two_modes_half_a_turn_apart():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    base = Rotation.random(random_state=0).as_matrix()
    near = np.stack([Rotation.from_rotvec(rng.normal(size=3) * 0.08).as_matrix() @ base for _ in range(30)])
    flip = np.diag([-1.0, 1.0, -1.0])  # half a turn about the object's y axis
    rotations = np.concatenate([near[:20], near[20:] @ flip])
    modes = candidate_modes(rotations, symmetric=False)
    assert [len(m) for m in modes] == [20, 10]
    assert set(modes[0]) == set(range(20))
    # About y the flip is unobservable: one mode.
    assert len(candidate_modes(rotations, symmetric=True)) == 1


def test_the_failures_come_first_worst_first():
    def obj(i, rot, trans):
        return ObjectView(i, f"o{i}", "mug", Pose(np.eye(3), np.zeros(3)), rot_err=rot, trans_err=trans)

    objects = [obj(0, 3.0, 1.0), obj(1, 12.0, 1.0), obj(2, 2.0, 9.0), obj(3, 4.0, 4.0)]
    first = ordered_objects(objects, "failures first", 10.0, 5.0)
    assert [o.index for o in first] == [2, 1, 0, 3]  # 9 cm is 1.8× its threshold, 12° 1.2×
    assert [o.index for o in ordered_objects(objects, "failures only", 10.0, 5.0)] == [2, 1]
    assert [o.index for o in ordered_objects(objects, "failures only", 15.0, 10.0)] == []
    assert [o.index for o in ordered_objects(objects, "in order", 10.0, 5.0)] == [0, 1, 2, 3]


def test_a_run_whose_data_moved_shows_the_objects_without_depth(eval_run, track_run, tmp_path):
    import shutil

    moved = tmp_path / "eval"
    shutil.copytree(eval_run, moved)
    metrics = json.loads((moved / "metrics.json").read_text())
    metrics["config"]["data"]["root"] = str(tmp_path / "gone")
    (moved / "metrics.json").write_text(json.dumps(metrics))
    view = load_run(moved)
    assert "no depth image" in view.notes[0] and view.frame_cloud(0) is None
    assert all(o.cloud is not None for o in view.objects())  # the clouds come with the candidates

    track = tmp_path / "track"
    shutil.copytree(track_run, track)
    summary = json.loads((track / "summary.json").read_text())
    summary["sequence"] = str(tmp_path / "gone")
    (track / "summary.json").write_text(json.dumps(summary))
    (track / "config.yaml").unlink()
    view = load_run(track)
    assert "not on this machine" in view.notes[0] and view.frame_cloud(0) is None
    objects = frame_objects(view, 1)  # frame 0 is the gt_noise initialisation: given, not scored
    assert objects and all(o.truth is None and o.cloud is None and o.rot_err is not None for o in objects)


def test_the_estimate_form_runs_predict_with_candidates(predict_output, tiny_ckpt):
    from argparse import Namespace

    from rfmpose.viewer.command import estimate_view

    opts = Namespace(ckpt=str(tiny_ckpt), input=str(predict_output.parent / "clouds.npz"), category=None, depth=None,
                     mask=None, intrinsics=None, instance=None, ranker="box_fit")
    view = estimate_view(opts)
    assert view.kind == "predict" and [o.category for o in view.objects()] == ["mug", "bowl"]
    assert view.score_kind == "box_fit" and "clouds.npz" in view.title
    assert all(o.candidates.score_rot is not None and o.candidates.keep_rot.sum() == math.ceil(DEFAULT_KEEP_RATIO * 50)
               for o in view.objects())


def test_predict_on_a_depth_image_keeps_the_image_cloud(tiny_world, tiny_ckpt, tmp_path):
    from rfmpose.cli import main

    prefix = tiny_world / "test" / "scene_1" / "0000"
    out = tmp_path / "p.json"
    assert main(["predict", "--depth", f"{prefix}_depth.png", "--mask", f"{prefix}_mask.png", "--instance", "1",
                 "--intrinsics", "591.0125,590.16775,322.525,244.11084", "--category", "bottle", "--ckpt",
                 str(tiny_ckpt), "--output", str(out), "--candidates", f"sampling.num_candidates={K}",
                 "sampling.steps=2"]) == 0
    view = load_run(out)
    assert view.frame_points is not None and len(view.frame_points) > 10 * len(view.objects()[0].cloud)
    cloud = view.frame_cloud(0)
    assert 0 < len(cloud.points) <= 60_000 and cloud.points.shape[1] == 3
