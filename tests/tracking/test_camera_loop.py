"""``tools/camera_loop.py``: the documented camera loop runs on a recording without label files."""

from __future__ import annotations

import shutil


def test_the_camera_loop_tracks_a_recording_frame_by_frame(tool, seq_dir, fm_ckpt, tmp_path, capsys):
    recording = tmp_path / "recording"
    recording.mkdir()
    for f in seq_dir.iterdir():
        if not f.name.endswith("_label.json"):
            shutil.copy(f, recording / f.name)
    assert tool("camera_loop").main(["--folder", str(recording), "--ckpt", str(fm_ckpt), "--frames", "3",
                                     "--threads", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    frame_lines = [line for line in out if line.startswith("frame ")]
    assert {line.split()[1] for line in frame_lines} == {"0", "1", "2"}
    assert all(" new " in line for line in frame_lines if line.startswith("frame 0 "))
    assert all(" tracked " in line for line in frame_lines if line.startswith("frame 2 "))
    assert out[-1].startswith("3 frames, ")


def test_the_camera_loop_names_a_missing_folder(tool, tmp_path, capsys):
    assert tool("camera_loop").main(["--folder", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err
