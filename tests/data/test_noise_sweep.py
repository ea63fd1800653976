"""tools/noise_sweep.py on the tiny world: a clean and a noisy row per checkpoint, and one row
per category and setting with --per-category."""

from __future__ import annotations

from pathlib import Path

import pytest

MODEL = Path(__file__).resolve().parents[2] / "rfmpose" / "assets" / "default_model.ckpt"


@pytest.fixture(scope="module")
def sweep(tool):
    return tool("noise_sweep")


def test_clean_noisy_and_per_category_rows(sweep, tiny_world, tmp_path, capsys):
    out = tmp_path / "sweep.md"
    code = sweep.main(["--ckpt", str(MODEL), "--strengths", "0,1", "--heldout", "", "--seeds", "0,1",
                       "--per-category", "--output", str(out), "data=synth_tiny", "sampling.num_candidates=4",
                       "sampling.steps=2", "eval.max_batches=1"])
    assert code == 0
    text = out.read_text()
    assert text == capsys.readouterr().out.strip() + "\n"
    lines = [line for line in text.splitlines() if line.startswith("| default_model.ckpt")]
    assert [line.split(" | ")[1] for line in lines[:2]] == ["clean", "detector × 1"]
    assert " ± " in lines[0]  # two seeds: a spread
    categories = [line for line in lines if ": " in line.split(" | ")[0]]
    assert len(categories) == 2 * 6
    seen = [line for line in categories if not line.rstrip(" |").endswith("-")]
    assert seen, "no category of the tiny world's first batch was scored"
