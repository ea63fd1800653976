"""Progress where the user waits: counts, elapsed time and time left, on a terminal or not."""

from __future__ import annotations

import io

from rfmpose import progress as progress_module
from rfmpose.progress import LineProgress, progress_bar


def test_line_progress_reports_counts_elapsed_and_time_left(monkeypatch):
    clock = iter([0.0, 30.0, 30.0, 60.0, 60.0, 90.0, 90.0])
    monkeypatch.setattr(progress_module.time, "monotonic", lambda: next(clock))
    out = io.StringIO()
    bar = LineProgress(4, "rendering default", "frame", stream=out)
    bar.update(1)  # 30 s after the start: a report with 3 frames left at 30 s each
    bar.update(1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines[0] == "[rfmpose] rendering default: 1/4 frames, 30s elapsed, ~1m30s left"
    assert lines[-1].startswith("[rfmpose] rendering default: 2/4 frames, 1m")


def test_progress_bar_off_a_terminal_prints_plain_lines(capsys):
    assert list(progress_bar(range(3), "cropping test", "frame")) == [0, 1, 2]
    err = capsys.readouterr().err
    assert "[rfmpose] cropping test: 3/3 frames" in err and "\r" not in err


def test_disabled_progress_prints_nothing(capsys):
    assert list(progress_bar(range(3), "cropping test", "frame", enabled=False)) == [0, 1, 2]
    assert capsys.readouterr().err == ""


def test_world_generation_says_where_the_world_goes_and_reports_progress(tmp_path, capsys):
    from rfmpose.data.synth import generate_world
    from rfmpose.testing.fixtures import TINY_WORLD

    root = generate_world(tmp_path / "w", seed=0, progress=True, **{**TINY_WORLD, "train_scenes": 1,
                                                                    "test_scenes": 1, "seq_count": 0})
    err = capsys.readouterr().err
    assert f"rendering the synthetic world into {root}" in err
    assert "[rfmpose] rendering w: " in err and "frames" in err


def test_eval_and_track_report_their_progress(tiny_world, tmp_path, capsys):
    """``rfmpose eval`` counts batches and ``rfmpose track`` frames on stderr, with time left."""
    from rfmpose.cli import main

    fast = ["sampling.num_candidates=4", "sampling.steps=2"]
    assert main(["eval", "ckpt=bundled", f"data.root={tiny_world}", "eval.map=false", "data.batch_size=4",
                 f"run_dir={tmp_path / 'ev'}", *fast]) == 0
    err = capsys.readouterr().err
    assert "[rfmpose] evaluating: " in err and " batches, " in err and "elapsed" in err
    seq = tiny_world / "seq" / "scene_1"
    assert main(["track", "--seq", str(seq), "ckpt=bundled", f"run_dir={tmp_path / 'tr'}",
                 "track.num_candidates=3", "track.steps=2", *fast]) == 0
    err = capsys.readouterr().err
    frames = len(list(seq.glob("*_depth.png")))
    assert f"[rfmpose] tracking: {frames}/{frames} frames" in err
