"""``tools/bench_speed.py`` runs (its quick mode on a tiny model) and prints every table."""

from __future__ import annotations


def test_the_speed_benchmark_runs_and_prints_its_tables(tool, fm_ckpt, tmp_path, capsys):
    out = tmp_path / "bench.md"
    assert tool("bench_speed").main(["--ckpt", str(fm_ckpt), "--quick", "--backends", "torch,fused", "--seq", "none",
                                     "--batch", "2", "--repeats", "1", "--threads", "1", "--output", str(out)]) == 0
    text = out.read_text()
    for table in ("### Latency", "### Parts of the pipeline", "### `PoseEstimator` end to end", "GFLOP/s"):
        assert table in text, table
    assert "| fused |" in text and "| CPU |" in text  # every figure names the machine
