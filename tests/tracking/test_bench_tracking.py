"""``tools/bench_tracking.py`` runs ``rfmpose track`` per setting, interleaved, and prints the table."""

from __future__ import annotations

import pytest

TINY = "data.num_points=64 track.num_candidates=3 track.steps=2 sampling.num_candidates=3 sampling.steps=3"


def test_the_tracking_benchmark_prints_accuracy_and_frame_rates_per_setting(tool, seq_dir, fm_ckpt, tmp_path):
    out = tmp_path / "bench.md"
    assert tool("bench_tracking").main(["--seq", str(seq_dir), "--ckpt", str(fm_ckpt), "--repeats", "2",
                                        "--setting", f"small={TINY}", "--setting", f"fewer={TINY} track.num_points=32",
                                        "--threads", "1", "--output", str(out)]) == 0
    text = out.read_text()
    assert "| CPU |" in text and "load average" in text  # every figure names the machine
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| small") or
            line.startswith("| fewer")}
    assert set(rows) == {"small", "fewer"}
    assert "track.num_points=32" in rows["fewer"] and " ± " in rows["small"]


def test_a_setting_without_a_name_is_refused(tool):
    with pytest.raises(SystemExit, match="NAME=OVERRIDES"):
        tool("bench_tracking").parse_setting("track.num_points=32")
