"""tools/plot_drift.py: per-frame error series from track.jsonl and the PNG."""

from __future__ import annotations

import json

import pytest


@pytest.fixture(scope="module")
def drift(tool):
    return tool("plot_drift")


def _line(frame, inst, cat, rot=None, trans=None, status="track"):
    r = {"frame": frame, "instance": inst, "category": cat, "status": status}
    if rot is not None:
        r.update(rot_err=rot, trans_err=trans)
    return r


def test_series_and_png(drift, tmp_path):
    lines = [_line(0, "a", "mug", 1.0, 2.0, "init"), _line(0, "b", "can", 3.0, 4.0, "init"),
             _line(1, "a", "mug", 5.0, 6.0), _line(1, "b", "can", status="lost"),
             _line(2, "a", "mug", 7.0, 1.0), _line(2, "b", "can", 9.0, 3.0)]
    path = tmp_path / "track.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in lines) + '{"frame": 3, "inst')  # torn tail
    s = drift.drift_series(drift.read_lines(path))
    assert s["a"] == {"frame": [0, 1, 2], "rot_err": [1.0, 5.0, 7.0], "trans_err": [2.0, 6.0, 1.0]}
    assert s["b"]["frame"] == [0, 2]
    assert s["mean"] == {"frame": [0, 1, 2], "rot_err": [2.0, 5.0, 8.0], "trans_err": [3.0, 6.0, 2.0]}
    assert drift.drift_series(lines, by="category")["can"]["rot_err"] == [3.0, 9.0]
    out = tmp_path / "d.png"
    assert drift.main([str(path), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000


def test_no_errors_is_an_error(drift, tmp_path, capsys):
    path = tmp_path / "track.jsonl"
    path.write_text(json.dumps(_line(0, "a", "mug")) + "\n")
    assert drift.main([str(path)]) == 2
    assert "no line has errors" in capsys.readouterr().err
    assert drift.main([str(tmp_path / "nope.jsonl")]) == 2
