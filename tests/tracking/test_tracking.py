"""Tracking over the same model (PoseModel.estimate): state carry-over, re-initialisation after a gap, the
streamed output surviving an interrupt, and the summary metrics."""

from __future__ import annotations

import json
import math
import signal

import lightning as L
import pytest
import torch

from rfmpose.data.sequences import SequenceFrame
from rfmpose.geometry.rotations import geodesic_angle
from rfmpose.metrics.errors import pose_errors
from rfmpose.registry import build
from rfmpose.tracking import (
    SUMMARY_FILE, TRACK_FILE, TrackSettings, format_summary, summarize, track_sequence,
)
from rfmpose.training.ppo import PPOModule

FAST = dict(num_candidates=3, steps=2, detect={"num_candidates": 3, "steps": 3})


def _lines(run_dir):
    return [json.loads(line) for line in (run_dir / TRACK_FILE).read_text().splitlines()]


def _by(lines, frame, key):
    (rec,) = [r for r in lines if r["frame"] == frame and r["instance"] == key]
    return rec


class _Spy:
    """Wraps a model method and records its calls (positional and keyword arguments)."""

    def __init__(self, monkeypatch, obj, name):
        self.calls = []
        original = getattr(obj, name)

        def wrapper(*args, **kwargs):
            self.calls.append((args, kwargs))
            return original(*args, **kwargs)

        monkeypatch.setattr(obj, name, wrapper)


def test_each_frame_starts_from_the_previous_estimate(fm, frames, tmp_path, monkeypatch):
    spy = _Spy(monkeypatch, fm, "sample")
    settings = TrackSettings(start_time=0.7, turns=0,  # one pass: one sample per frame, every candidate from the seed
                             motion="centroid", smoothing=1.0,  # the seed re-centred, the estimate recorded as it is
                             **{**FAST, "detect": {**FAST["detect"], "refine": {"passes": 0}}})
    cb = track_sequence(fm, frames, tmp_path, settings)
    lines = _lines(tmp_path)
    keys = list(frames[0].samples)
    assert all(set(f.samples) == set(keys) for f in frames)  # no gaps in this sequence
    # Frame 0 is the perturbed ground truth (no network); frames 1..5 each sample once.
    assert [r["status"] for r in lines if r["frame"] == 0] == ["init"] * len(keys)
    assert len(spy.calls) == len(frames) - 1
    for k, (args, kwargs) in enumerate(spy.calls, start=1):
        points = args[0]
        assert torch.equal(points, torch.stack([frames[k].samples[key]["points"] for key in keys]))
        assert kwargs["t0"] == 0.7 and args[1] == 3 and args[2] == 2
        prev = [_by(lines, k - 1, key) for key in keys]
        R_prev = torch.tensor([r["R"] for r in prev])
        t_prev = torch.tensor([r["t"] for r in prev])
        c_prev = torch.stack([frames[k - 1].samples[key]["points"].mean(0) for key in keys])
        c_new = points.mean(1)
        # Re-centred: the previous offset from the observed centroid, kept.
        expected = fm.encode_pose(R_prev, t_prev - c_prev + c_new, points)
        torch.testing.assert_close(kwargs["x_init"], expected, atol=1e-5, rtol=1e-5)
        assert all(_by(lines, k, key)["status"] == "track" for key in keys)
    # The frame-0 seed is the ground truth perturbed (errors > 0, small) and is not scored.
    first = [r for r in lines if r["frame"] == 0]
    assert all(not r["scored"] and 0 < r["rot_err"] < 30 and r["trans_err"] < 15 for r in first)
    assert cb.states[keys[0]].last_frame == len(frames) - 1


def test_tracked_frames_are_refined_from_their_own_estimate(fm, frames, tmp_path, monkeypatch):
    """With the default refinement each tracked frame samples twice: from the previous estimate
    at t0, then from this frame's estimate at the refinement's start, with its steps."""
    from rfmpose.inference.refinement import Refinement

    DEFAULT_REFINE = Refinement()

    spy = _Spy(monkeypatch, fm, "sample")
    track_sequence(fm, frames[:3], tmp_path, TrackSettings(start_time=0.7, **FAST))
    starts = [(kwargs["t0"], args[2]) for args, kwargs in spy.calls]
    assert starts == [(0.7, 2), (DEFAULT_REFINE.start, DEFAULT_REFINE.steps)] * 2


def test_tracked_instances_read_the_first_num_points_of_their_sample_and_detections_all(fm, frames, tmp_path,
                                                                                      monkeypatch):
    spy = _Spy(monkeypatch, fm, "sample")
    detect = {**FAST["detect"], "refine": {"passes": 0}, "cloud_filter": "none"}
    track_sequence(fm, frames[:3], tmp_path, TrackSettings(init="detect", num_points=24, **{**FAST, "detect": detect}))
    keys = list(frames[0].samples)
    shapes = [args[0].shape for args, _ in spy.calls]
    assert shapes == [(len(keys), 64, 3), (len(keys), 24, 3), (len(keys), 24, 3)]  # detected, then tracked
    for k, (args, _) in enumerate(spy.calls[1:], start=1):
        assert torch.equal(args[0], torch.stack([frames[k].samples[key]["points"][:24] for key in keys]))
    with pytest.raises(ValueError, match="track.num_points"):
        TrackSettings(num_points=8)


def test_turned_seeds_turn_only_mugs_about_their_own_axis():
    from rfmpose.categories import CATEGORIES
    from rfmpose.geometry.rotations import random_rotation
    from rfmpose.tracking.module import turned_seeds

    R, t = random_rotation(3, generator=torch.Generator().manual_seed(0)), torch.randn(3, 3)
    category = torch.tensor([CATEGORIES.index("mug"), CATEGORIES.index("bowl"), CATEGORIES.index("mug")])
    R_k, t_k = turned_seeds(R, t, category, 8, 3)
    assert R_k.shape == (3, 8, 3, 3) and torch.equal(t_k, t[:, None].expand(3, 8, 3))
    assert torch.equal(R_k[1], R[1].expand(8, 3, 3)) and torch.equal(R_k[:, :5], R[:, None].expand(3, 5, 3, 3))
    for i in (0, 2):
        for j, angle in zip(range(5, 8), (90.0, 180.0, 270.0)):
            relative = R[i].T @ R_k[i, j]  # a turn about the object's own y axis
            torch.testing.assert_close(relative[:, 1], torch.tensor([0.0, 1.0, 0.0]), atol=1e-5, rtol=0)
            got = math.degrees(math.atan2(float(relative[0, 2]), float(relative[0, 0]))) % 360
            assert got == pytest.approx(angle, abs=1e-3)


def test_a_tracked_mug_starts_some_candidates_from_its_pose_turned(fm, frames, tmp_path, monkeypatch):
    from rfmpose.categories import CATEGORIES

    spy = _Spy(monkeypatch, fm, "estimate")
    settings = TrackSettings(turns=2, **{**FAST, "num_candidates": 4})
    track_sequence(fm, frames[:2], tmp_path, settings)
    ((args, kwargs),) = [(a, k) for a, k in spy.calls if "x_init" in k]
    keys = list(frames[1].samples)
    category = torch.stack([frames[1].samples[k]["category"] for k in keys])
    x = kwargs["x_init"]
    assert x.shape[:2] == (len(keys), 4) and CATEGORIES.index("mug") in category.tolist()
    for i, cat in enumerate(category.tolist()):
        same = torch.allclose(x[i, 3], x[i, 0])
        assert same == (cat != CATEGORIES.index("mug")), CATEGORIES[cat]
        assert torch.equal(x[i, 1], x[i, 0])  # the first K − turns are the pose itself


def test_gt_noise_initialisation_is_seeded(fm, frames, tmp_path):
    runs = []
    for seed, sub in ((3, "a"), (3, "b"), (4, "c")):
        track_sequence(fm, frames[:1], tmp_path / sub, TrackSettings(seed=seed, **FAST))
        runs.append([r["R"] for r in _lines(tmp_path / sub)])
    assert runs[0] == runs[1] and runs[0] != runs[2]


def _with_gap(frames, key, gap):
    out = []
    for f in frames:
        samples = {k: v for k, v in f.samples.items() if not (k == key and f.index in gap)}
        out.append(SequenceFrame(f.index, f.frame_id, samples))
    return out


@pytest.mark.parametrize("init", ["gt_noise", "detect"])
def test_an_instance_back_after_a_gap_is_reinitialised(fm, frames, tmp_path, monkeypatch, init):
    key = list(frames[0].samples)[1]
    seq = _with_gap(frames, key, gap={2, 3})
    est = _Spy(monkeypatch, fm, "estimate")
    track_sequence(fm, seq, tmp_path, TrackSettings(init=init, **FAST))
    # Tracked instances warm-start estimate from their seeds; full single-frame estimates do not.
    tracked = [(args, kwargs) for args, kwargs in est.calls if "x_init" in kwargs]
    detected = [(args, kwargs) for args, kwargs in est.calls if "x_init" not in kwargs]
    assert len(tracked) == len(frames) - 1  # frames 1..5, one batched call each
    assert all(kwargs["t0"] == TrackSettings().start_time and (args[1].num_candidates, args[1].steps) == (3, 2)
               for args, kwargs in tracked)
    lines = _lines(tmp_path)
    last = _by(lines, 1, key)
    for k in (2, 3):  # absent: keeps its last pose, not scored
        lost = _by(lines, k, key)
        assert lost["status"] == "lost" and not lost["scored"] and lost["last_frame"] == 1
        assert lost["R"] == last["R"] and lost["t"] == last["t"] and "rot_err" not in lost
    back = _by(lines, 4, key)
    assert back["status"] == "init" and back["init"] == init and back["reinit"]
    assert back["scored"] == (init == "detect")
    assert _by(lines, 5, key)["status"] == "track"
    others = [k for k in frames[0].samples if k != key]
    assert all(_by(lines, 4, k)["status"] == "track" for k in others)
    if init == "detect":
        # A full single-frame estimate for every instance at frame 0, for the returning one at 4.
        sizes = [args[0]["points"].shape[0] for args, _ in detected]
        assert sizes == [len(frames[0].samples), 1]
        torch.testing.assert_close(detected[1][0][0]["points"][0], frames[4].samples[key]["points"])
        assert (detected[1][0][1].num_candidates, detected[1][0][1].steps) == (3, 3)  # detect K, H
        assert "t0" not in detected[1][1]
    else:
        assert detected == []
        # The re-initialisation is the frame-4 ground truth perturbed, not the old pose.
        gt = frames[4].samples[key]
        angle = math.degrees(float(geodesic_angle(torch.tensor(back["R"]), gt["R"])))
        assert angle < 30 and back["R"] != last["R"]


class _StopAt(L.Callback):
    """Raises at the start of frame ``n``; first reads the stream as another process would (the
    hidden staging file beside track.jsonl), so the test sees what was flushed."""

    def __init__(self, n, folder):
        self.n, self.folder, self.seen = n, folder, None

    def on_predict_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0):
        if batch_idx == self.n:
            (staging,) = self.folder.glob(f".{TRACK_FILE}.*.tmp")
            self.seen = staging.read_text()
            raise RuntimeError(f"stop at frame {self.n}")


def _earlier_run(folder):
    """The files of an earlier track run in ``folder``; returns their contents."""
    files = {TRACK_FILE: '{"frame": 0}\n', SUMMARY_FILE: '{"earlier": true}\n', "config.yaml": "earlier: run\n"}
    for name, text in files.items():
        (folder / name).write_text(text)
    return files


def _contents(folder):
    return {p.name: p.read_text() for p in folder.iterdir()}


def test_a_run_that_stops_early_leaves_the_earlier_run_and_no_staging_file(fm, frames, tmp_path):
    """Lines stream frame by frame into a hidden staging file; a failure part way (a truncated
    depth image, ...) removes it and leaves the folder's earlier run as it was, not a mix."""
    earlier = _earlier_run(tmp_path)
    n = 3
    stop = _StopAt(n, tmp_path)
    with pytest.raises(RuntimeError, match="stop at frame 3"):
        track_sequence(fm, frames, tmp_path, TrackSettings(**FAST), callbacks=[stop], files={"config.yaml": "new\n"})
    assert stop.seen.endswith("\n")  # flushed frame by frame, never half a frame
    lines = [json.loads(line) for line in stop.seen.splitlines()]
    assert len(lines) == n * len(frames[0].samples) and sorted({r["frame"] for r in lines}) == list(range(n))
    assert all(len(r["R"]) == 3 and len(r["t"]) == 3 for r in lines)
    assert _contents(tmp_path) == earlier  # the earlier run's three files, nothing hidden beside them
    cb = track_sequence(fm, frames, tmp_path, TrackSettings(**FAST), files={"config.yaml": "new\n"})
    assert _contents(tmp_path).keys() == earlier.keys() and (tmp_path / "config.yaml").read_text() == "new\n"
    assert len(_lines(tmp_path)) == len(cb.records) and json.loads((tmp_path / SUMMARY_FILE).read_text())["frames"] == 6


class _CtrlC(L.Callback):
    def on_predict_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0):
        if batch_idx == 2:
            raise KeyboardInterrupt


def test_ctrl_c_raises_keyboard_interrupt_and_leaves_the_folder_as_it_was(fm, frames, tmp_path, capsys):
    handler = signal.getsignal(signal.SIGINT)
    earlier = _earlier_run(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        track_sequence(fm, frames, tmp_path, TrackSettings(**FAST), callbacks=[_CtrlC()])
    assert signal.getsignal(signal.SIGINT) == handler
    assert f"interrupted after 2 frames; nothing was written ({tmp_path} was left as it was)" in capsys.readouterr().err
    assert _contents(tmp_path) == earlier


@pytest.mark.parametrize("output", [TRACK_FILE, SUMMARY_FILE, "config.yaml"])
@pytest.mark.parametrize("kind", ["to_a_file", "to_dev_null"])
def test_an_output_that_is_a_link_is_refused_before_anything_is_written(fm, frames, tmp_path, output,
                                                                                   kind):
    from rfmpose.errors import UserError

    target = tmp_path / "elsewhere.txt"
    target.write_text("not yours\n")
    (tmp_path / output).symlink_to(target if kind == "to_a_file" else "/dev/null")
    with pytest.raises(UserError, match="symbolic link; rfmpose does not replace links or write through them"):
        track_sequence(fm, frames, tmp_path, TrackSettings(**FAST), files={"config.yaml": "new\n"})
    assert target.read_text() == "not yours\n" and sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["elsewhere.txt", output])


def test_summary_against_hand_computed_values():
    def rec(cat, rot, trans, scored=True, status="track"):
        return {"category": cat, "rot_err": rot, "trans_err": trans, "scored": scored, "status": status}

    records = [
        rec("bottle", 2.0, 1.0), rec("bottle", 4.0, 6.0), rec("bottle", 8.0, 3.0),
        rec("mug", 1.0, 1.0), rec("mug", 3.0, 4.9),
        rec("mug", 90.0, 90.0, scored=False, status="init"),   # gt_noise init: not scored
        {"category": "can", "scored": False, "status": "lost"},  # lost: no errors
    ]
    timing = {"frames": 10, "network_frames": 8, "network_s": 2.0, "data_s": 0.5, "wall_s": 4.0}
    s = summarize(records, timing)
    assert s["frames"] == 10 and s["lines"] == 7 and s["scored"] == 5
    assert s["timing"]["fps_network"] == pytest.approx(4.0)
    assert s["timing"]["fps_data"] == pytest.approx(20.0)
    assert s["timing"]["fps_end_to_end"] == pytest.approx(2.5)
    per = s["metrics"]["per_category"]
    assert set(per) == {"bottle", "mug"}
    assert per["bottle"]["rot_err"] == pytest.approx(14 / 3)
    assert per["bottle"]["trans_err"] == pytest.approx(10 / 3)
    assert per["bottle"]["5deg5cm"] == pytest.approx(1 / 3)
    assert per["bottle"]["count"] == 3
    assert per["mug"]["rot_err"] == pytest.approx(2.0)
    assert per["mug"]["trans_err"] == pytest.approx(2.95)
    assert per["mug"]["5deg5cm"] == pytest.approx(1.0)
    mean = s["metrics"]["mean"]
    assert mean["rot_err"] == pytest.approx((14 / 3 + 2) / 2)
    assert mean["trans_err"] == pytest.approx((10 / 3 + 2.95) / 2)
    assert mean["5deg5cm"] == pytest.approx((1 / 3 + 1) / 2)
    table = format_summary(s)
    assert "| bottle     |     3 |      4.67 |       3.33 |      33.3 |" in table
    assert "| mean       |     5 |      3.33 |       3.14 |      66.7 |" in table
    assert summarize([], {"frames": 0})["metrics"] is None


def test_run_errors_and_summary_match_the_stream(fm, frames, tmp_path):
    cb = track_sequence(fm, frames, tmp_path, TrackSettings(init="detect", **FAST))
    lines = _lines(tmp_path)
    saved = json.loads((tmp_path / SUMMARY_FILE).read_text())
    assert saved["scored"] == cb.summary["scored"] == len(lines)  # detect: every line predicted
    # Errors of each line against the frame's ground truth.
    for r in lines:
        gt = frames[r["frame"]].samples[r["instance"]]
        rot_err, trans_err = pose_errors(torch.tensor([r["R"]]), torch.tensor([r["t"]]), gt["R"][None],
                                         gt["t"][None], gt["category"][None], gt["handle_visible"][None])
        assert r["rot_err"] == pytest.approx(float(rot_err[0]), abs=1e-3)
        assert r["trans_err"] == pytest.approx(float(trans_err[0]), abs=1e-3)
    for cat, v in saved["metrics"]["per_category"].items():
        mine = [r for r in lines if r["category"] == cat]
        assert v["count"] == len(mine)
        assert v["rot_err"] == pytest.approx(sum(r["rot_err"] for r in mine) / len(mine), abs=1e-4)
        acc = sum(r["rot_err"] <= 5 and r["trans_err"] <= 5 for r in mine) / len(mine)
        assert v["5deg5cm"] == pytest.approx(acc)
    t = saved["timing"]
    assert t["frames"] == t["network_frames"] == len(frames)
    assert t["network_s"] > 0 and t["data_s"] > 0 and t["wall_s"] >= t["network_s"]
    assert t["fps_end_to_end"] == pytest.approx(len(frames) / t["wall_s"])


def test_ppo_ranks_tracked_candidates_by_its_critic(fm_ckpt, frames, tmp_path, monkeypatch):
    ppo = PPOModule.from_fm_checkpoint(str(fm_ckpt)).net.eval()
    seen = []
    original = ppo.critic.forward

    def forward(x, t, cond, local_points=None):
        seen.append((tuple(x.shape), float(t.reshape(-1)[0]), None if local_points is None else tuple(local_points.shape)))
        return original(x, t, cond, local_points)

    monkeypatch.setattr(ppo.critic, "forward", forward)
    ranked = []
    auto = build("ranker", "auto")

    class Ranker:
        ranks_by = "value"  # the model computes the critic's values for rankers that read them

        def __call__(self, rot, trans, rho, num_candidates=None, batch_size=None):
            ranked.append(rot is not None and trans is not None)
            return auto(rot, trans, rho, num_candidates, batch_size)

    track_sequence(ppo, frames[:3], tmp_path, TrackSettings(start_time=0.5, num_candidates=4, steps=2,
                                                            detect={"refine": {"passes": 0}, "ranker": Ranker()}))
    b = len(frames[0].samples)
    # Two tracked frames, each: critic at s_{H'-1} on the B·K states, t = 1 - (1 - t0)/H', with
    # each state's view of its object's points.
    p = ppo.critic.num_points
    assert seen == [((b * 4, ppo.pose.dim), 0.75, (b * 4, p, 3) if p else None)] * 2
    assert ranked == [True, True]
    assert all(r["status"] == "track" for r in _lines(tmp_path) if r["frame"] > 0)
    # A ranker that reads no scores: the critic is not run at all.
    seen.clear()
    track_sequence(ppo, frames[:3], tmp_path / "none",
                   TrackSettings(start_time=0.5, num_candidates=4, steps=2, detect={"ranker": "none"}))
    assert seen == []
    assert all(r["status"] == "track" for r in _lines(tmp_path / "none") if r["frame"] > 0)


def test_without_ground_truth(fm, frames, tmp_path):
    from rfmpose.errors import UserError

    bare = [SequenceFrame(f.index, f.frame_id,
                          {k: {n: v for n, v in s.items() if n not in ("R", "t")} for k, s in f.samples.items()})
            for f in frames[:3]]
    cb = track_sequence(fm, bare, tmp_path / "det", TrackSettings(init="detect", **FAST))
    lines = _lines(tmp_path / "det")
    assert len(lines) == 3 * len(frames[0].samples)
    assert all("rot_err" not in r and not r["scored"] for r in lines)
    assert cb.summary["metrics"] is None and "no ground truth" in format_summary(cb.summary)
    with pytest.raises(UserError, match="track.init=gt_noise needs ground truth"):
        track_sequence(fm, bare, tmp_path / "gt", TrackSettings(init="gt_noise", **FAST))


def test_lines_carry_the_size_of_a_model_with_a_size_head(frames, tmp_path):
    torch.manual_seed(0)
    from rfmpose.models.pose_model import PoseModel

    sized = PoseModel(encoder={"name": "pointnet", "widths": [16, 32]},
                      size_head={"name": "mlp", "hidden_dim": 16}).eval()
    for init in ("detect", "gt_noise"):  # detect: estimate every frame; gt_noise: track
        run = tmp_path / init
        track_sequence(sized, frames, run, TrackSettings(init=init, **FAST))
        lines = [r for r in _lines(run) if r["status"] != "lost"]
        ran = [r for r in lines if r["status"] == "track" or r["init"] == "detect"]
        assert ran and all(len(r["size"]) == 3 and min(r["size"]) > 0 for r in ran)
        assert all("size" not in r for r in lines if r not in ran)
