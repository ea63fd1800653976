"""``rfmpose track --seq PATH ckpt=...`` in-process: synthetic and REAL275-layout folders, and
one-line errors for a missing sequence or checkpoint."""

from __future__ import annotations

import json
import shutil

import pytest

from rfmpose.cli import main
from rfmpose.tracking import SUMMARY_FILE, TRACK_FILE

FAST = ["data.num_points=64", "track.num_candidates=3", "track.steps=2", "sampling.num_candidates=3",
        "sampling.steps=3"]


def _track(seq, ckpt, run_dir, *extra):
    return main(["track", "--seq", str(seq), f"ckpt={ckpt}", f"run_dir={run_dir}", *FAST, *extra])


def test_track_a_synthetic_sequence(seq_dir, fm_ckpt, tmp_path, capsys):
    assert _track(seq_dir, fm_ckpt, tmp_path) == 0
    out = capsys.readouterr().out
    print(out)  # the example table of the report
    lines = [json.loads(x) for x in (tmp_path / TRACK_FILE).read_text().splitlines()]
    summary = json.loads((tmp_path / SUMMARY_FILE).read_text())
    assert summary["frames"] == 6 and summary["lines"] == len(lines) == 6 * 4
    assert summary["sequence"] == str(seq_dir) and summary["settings"]["steps"] == 2
    assert lines[0]["frame_id"].startswith("synth/seq/scene_1/")
    assert "| mean       |    20 |" in out  # 5 tracked frames × 4 instances scored
    assert "FPS  network" in out and f"wrote {tmp_path / TRACK_FILE}" in out
    for cat in summary["metrics"]["per_category"]:
        assert f"| {cat:<10} |" in out


def test_track_a_real275_layout_scene(seq_dir, fm_ckpt, tmp_path, capsys):
    scene = tmp_path / "NOCS" / "Real" / "test" / "scene_1"
    shutil.copytree(seq_dir, scene)
    run = tmp_path / "run"
    assert _track(scene, fm_ckpt, run, "track.init=detect", "track.steps=null") == 0
    capsys.readouterr()
    lines = [json.loads(x) for x in (run / TRACK_FILE).read_text().splitlines()]
    assert {r["frame_id"].rsplit("/", 1)[0] for r in lines} == {"Real/test/scene_1"}
    assert [r["init"] for r in lines if r["frame"] == 0] == ["detect"] * 4
    summary = json.loads((run / SUMMARY_FILE).read_text())
    assert summary["scored"] == 24 and summary["settings"]["steps"] == 1  # round(0.3 · 3)


@pytest.mark.parametrize("case", ["missing", "empty", "no_seq", "file"])
def test_bad_sequence_is_a_one_line_error(case, fm_ckpt, tmp_path, capsys):
    seq = {"missing": tmp_path / "nope", "empty": tmp_path / "empty", "file": tmp_path / "f.txt"}.get(case)
    (tmp_path / "empty").mkdir()
    (tmp_path / "f.txt").write_text("x")
    args = ["track", f"ckpt={fm_ckpt}", f"run_dir={tmp_path / 'run'}"]
    if seq is not None:
        args[1:1] = ["--seq", str(seq)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert (str(seq) if seq is not None else "--seq PATH") in err
    assert not (tmp_path / "run" / TRACK_FILE).exists()


@pytest.mark.parametrize("ckpt", ["missing", "baseline:centroid"])
def test_bad_checkpoint_is_a_one_line_error(ckpt, seq_dir, tmp_path, capsys):
    path = tmp_path / "missing.ckpt"
    args = ["track", "--seq", str(seq_dir), f"run_dir={tmp_path / 'run'}"]
    if ckpt == "missing":
        args.append(f"ckpt={path}")
    else:
        args.append(f"ckpt={ckpt}")
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert {"missing": str(path), "baseline:centroid": "baseline"}[ckpt] in err


def test_track_without_ckpt_runs_the_bundled_model(seq_dir, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["track", "--seq", str(seq_dir), f"run_dir={run}", *FAST]) == 0
    capsys.readouterr()
    assert json.loads((run / SUMMARY_FILE).read_text())["checkpoint"] == "bundled"


@pytest.mark.parametrize("override, named", [("track.init=noisy", "noisy"), ("track.start_time=1.0", "start_time"),
                                             ("track.num_candidates=2.5", "track.num_candidates=2.5: track.num_candidates is an integer"),
                                             ("track.steps=0", "track.steps=0; expected an integer >= 1"),
                                             ("track.min_points=many", "track.min_points is an integer"),
                                             ("track.num_points=8", "track.num_points"),
                                             ("track.workers=-1", "track.workers=-1; expected an integer >= 0")])
def test_bad_track_settings_are_one_line_errors(override, named, seq_dir, fm_ckpt, tmp_path, capsys):
    assert _track(seq_dir, fm_ckpt, tmp_path, override) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and named in err


def test_a_first_frame_meta_that_is_not_utf8_is_a_one_line_error(seq_dir, fm_ckpt, tmp_path, capsys):
    scene = tmp_path / "scene_1"
    shutil.copytree(seq_dir, scene)
    meta = scene / "0000_meta.txt"
    meta.write_bytes(meta.read_bytes().replace(b"\n", " caf\xe9\n".encode("latin-1"), 1))
    assert _track(scene, fm_ckpt, tmp_path / "run") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith(f"rfmpose track: error: meta file {meta} is not UTF-8 text (byte 0xe9 at offset")
    assert not (tmp_path / "run" / TRACK_FILE).exists()


def test_a_sequence_of_a_world_of_an_unknown_version_is_refused(seq_dir, fm_ckpt, tmp_path, capsys):
    world = tmp_path / "world"
    shutil.copytree(seq_dir, world / "seq" / "scene_1")
    info = json.loads((seq_dir.parent.parent / "world.json").read_text())
    (world / "world.json").write_text(json.dumps({**info, "version": 999}))
    assert _track(world / "seq" / "scene_1", fm_ckpt, tmp_path / "run") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{world / 'world.json'} has version 999; expected version 1" in err


def _recording(seq_dir, root):
    """A recording as a robot makes it: the sequence's depth, masks and meta files, no labels."""
    scene = root / "my_robot" / "recording_1"
    scene.mkdir(parents=True)
    for f in seq_dir.iterdir():
        if not f.name.endswith("_label.json"):
            shutil.copy(f, scene / f.name)
    return scene


def test_track_a_recording_without_label_files(seq_dir, fm_ckpt, tmp_path, capsys):
    """Self-initialised (init=auto is detect without labels), nothing scored, the frame rate reported."""
    scene = _recording(seq_dir, tmp_path)
    run = tmp_path / "run"
    assert _track(scene, fm_ckpt, run) == 0
    capsys.readouterr()
    lines = [json.loads(x) for x in (run / TRACK_FILE).read_text().splitlines()]
    summary = json.loads((run / SUMMARY_FILE).read_text())
    assert [r["init"] for r in lines if r["frame"] == 0] == ["detect"] * 4
    assert all(r["status"] == "track" for r in lines if r["frame"] > 0)
    assert summary["scored"] == 0 and not summary["labelled"] and summary["timing"]["fps_end_to_end"] > 0
    assert all("rot_err" not in r for r in lines)
    # With the labels the same frames give the same poses: labels are read for scoring only.
    labelled = tmp_path / "labelled"
    assert _track(seq_dir, fm_ckpt, labelled, "track.init=detect") == 0
    capsys.readouterr()
    with_labels = [json.loads(x) for x in (labelled / TRACK_FILE).read_text().splitlines()]
    assert [r["R"] for r in lines] == [r["R"] for r in with_labels]


def test_intrinsics_of_a_recording(seq_dir, fm_ckpt, tmp_path, capsys):
    """--intrinsics, else the folder's intrinsics file, change the clouds; a bad one is a one-line error."""
    scene = _recording(seq_dir, tmp_path)
    runs = {}
    for name, extra in (("default", []), ("flag", ["--intrinsics", "400,400,320,240"])):
        assert _track(scene, fm_ckpt, tmp_path / name, *extra) == 0
        runs[name] = [json.loads(x)["t"] for x in (tmp_path / name / TRACK_FILE).read_text().splitlines()]
    (scene / "intrinsics.txt").write_text("400 400 320 240\n")
    assert _track(scene, fm_ckpt, tmp_path / "file") == 0
    runs["file"] = [json.loads(x)["t"] for x in (tmp_path / "file" / TRACK_FILE).read_text().splitlines()]
    assert runs["flag"] == runs["file"] != runs["default"]
    capsys.readouterr()
    assert _track(scene, fm_ckpt, tmp_path / "bad", "--intrinsics", "400,0,320,240") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fx and fy must be positive" in err


def test_gt_noise_on_a_recording_without_labels_is_refused_before_any_output(seq_dir, fm_ckpt, tmp_path, capsys):
    scene = _recording(seq_dir, tmp_path)
    run = tmp_path / "run"
    assert _track(scene, fm_ckpt, run, "track.init=gt_noise") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no label files" in err and "track.init=detect" in err
    assert not (run / TRACK_FILE).exists()


@pytest.mark.parametrize("refusal", [["track.init=gt_noise"], ["--intrinsics", "1,2,3"], ["ckpt=missing.ckpt"]])
def test_a_refused_track_leaves_an_existing_run_folder_as_it_was(refusal, seq_dir, fm_ckpt, tmp_path, capsys):
    scene = _recording(seq_dir, tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("an earlier run\n")
    flags = refusal if refusal[0].startswith("--") else []
    args = ["track", "--seq", str(scene), *flags, f"run_dir={run}", *FAST, *(refusal if not flags else [])]
    if not any(a.startswith("ckpt=") for a in refusal):
        args.append(f"ckpt={fm_ckpt}")
    assert main(args) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert (run / "config.yaml").read_text() == "an earlier run\n" and sorted(p.name for p in run.iterdir()) == ["config.yaml"]


def test_a_frame_with_its_own_intrinsics(seq_dir, fm_ckpt, tmp_path, capsys):
    """A camera that changes (zoom, resolution): a frame's NNNN_intrinsics.txt is its camera."""
    scene = _recording(seq_dir, tmp_path)
    assert _track(scene, fm_ckpt, tmp_path / "same") == 0
    frames = sorted(p.name[:4] for p in scene.glob("*_meta.txt"))
    (scene / f"{frames[3]}_intrinsics.txt").write_text("450 450 320 240\n")
    assert _track(scene, fm_ckpt, tmp_path / "zoom") == 0
    capsys.readouterr()
    same, zoom = ([json.loads(x) for x in (tmp_path / run / TRACK_FILE).read_text().splitlines()]
                  for run in ("same", "zoom"))
    assert [r["t"] for r in same if r["frame"] < 3] == [r["t"] for r in zoom if r["frame"] < 3]
    assert [r["t"] for r in same if r["frame"] == 3] != [r["t"] for r in zoom if r["frame"] == 3]


def _earlier_track(seq_dir, fm_ckpt, run, capsys):
    """A finished track run in ``run``; returns its files' bytes."""
    assert _track(seq_dir, fm_ckpt, run) == 0
    capsys.readouterr()
    return {p.name: p.read_bytes() for p in run.iterdir()}


@pytest.mark.parametrize("kind", ["link", "fifo"])
def test_track_outputs_that_are_links_or_devices_are_refused_before_any_work(kind, seq_dir, fm_ckpt, tmp_path,
                                                                              capsys):
    """track.jsonl a link (to any file) or not a regular file: refused as every output is, nothing changed."""
    import os

    run = tmp_path / "run"
    _earlier_track(seq_dir, fm_ckpt, run, capsys)
    elsewhere = tmp_path / "elsewhere.txt"
    elsewhere.write_text("not yours\n")
    (run / TRACK_FILE).unlink()
    if kind == "link":
        (run / TRACK_FILE).symlink_to(elsewhere)
    else:
        os.mkfifo(run / TRACK_FILE)  # opened for writing, a FIFO would block: as a device, never written
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and not p.is_symlink()}
    assert _track(seq_dir, fm_ckpt, run) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    what = "is a symbolic link; rfmpose does not replace links" if kind == "link" else "is not a regular file"
    assert err.startswith(f"rfmpose track: error: {run / TRACK_FILE} {what}")
    assert elsewhere.read_text() == "not yours\n"
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and not p.is_symlink()} == before
    assert sorted(p.name for p in run.iterdir()) == ["config.yaml", SUMMARY_FILE, TRACK_FILE]


def test_a_track_that_fails_mid_run_leaves_the_earlier_run_as_it_was(seq_dir, fm_ckpt, tmp_path, capsys):
    """A truncated 0003_depth.png stops the run at frame 3: the folder keeps the earlier run's
    track.jsonl, summary.json and config.yaml (not a mix of two runs), and no staging file."""
    scene = tmp_path / "scene_1"
    shutil.copytree(seq_dir, scene)
    run = tmp_path / "run"
    before = _earlier_track(scene, fm_ckpt, run, capsys)
    depth = scene / "0003_depth.png"
    depth.write_bytes(depth.read_bytes()[:200])
    assert _track(scene, fm_ckpt, run, "seed=7") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"rfmpose track: error: cannot read image {depth}")
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before  # every name, hidden ones too
    fresh = tmp_path / "fresh"
    assert _track(scene, fm_ckpt, fresh) == 2
    capsys.readouterr()
    assert not fresh.exists()  # a folder the failed run made is removed again


@pytest.mark.parametrize("holds", ["eval", "yours"])
def test_track_into_a_folder_of_another_run_or_of_your_files_is_refused(holds, seq_dir, fm_ckpt, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    files = {"eval": {"metrics.json": "{}\n", "predictions.jsonl": "", "config.yaml": "task: eval\n"},
             "yours": {"config.yaml": "my: settings\n"}}[holds]
    for name, text in files.items():
        (run / name).write_text(text)
    assert _track(seq_dir, fm_ckpt, run) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert {"eval": f"run_dir={run} holds the results of an earlier eval run (metrics.json, predictions.jsonl); "
                    "track writes into a new or empty folder or an earlier track run's",
            "yours": f"run_dir={run} is not empty and not an earlier track run (no summary.json; it holds "
                     "config.yaml)"}[holds] in err
    assert {p.name: p.read_text() for p in run.iterdir()} == files


def test_frames_read_by_a_worker_process_give_the_same_run(seq_dir, fm_ckpt, tmp_path, capsys):
    for workers in (0, 1):
        assert _track(seq_dir, fm_ckpt, tmp_path / f"w{workers}", f"track.workers={workers}") == 0
    runs = [[json.loads(x) for x in (tmp_path / f"w{w}" / TRACK_FILE).read_text().splitlines()] for w in (0, 1)]
    strip = ("frame_net_ms", "frame_data_ms")
    assert [{k: v for k, v in r.items() if k not in strip} for r in runs[0]] == \
        [{k: v for k, v in r.items() if k not in strip} for r in runs[1]]
