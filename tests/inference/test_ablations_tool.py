"""tools/ablations.py without a stage-2 checkpoint: the stage-1 ranking × aggregation table and
the keep-ratio table over evaluation seeds, on the tiny world."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "rfmpose" / "assets" / "default_model.ckpt"


@pytest.fixture(scope="module")
def ablations(tool):
    return tool("ablations")


def test_stage_one_aggregation_table(ablations, tiny_world, tmp_path, capsys):
    out = tmp_path / "abl.md"
    assert ablations.main(["--fm", str(MODEL), "--seeds", "0,1", "--max-batches", "1", "--output", str(out),
                           "data=synth_tiny"]) == 0
    text = out.read_text()
    assert "Stage-1 ranking × aggregation" in text and "seeds 0, 1" in text
    first, ratios = text.split("### Keep ratio ρ × ranker")
    rows = [line for line in first.splitlines() if line.startswith("| `")]
    assert [r.split(" | ")[0] for r in rows] == ["| `none`", "| `box_fit`"]
    for r in rows:
        cells = r.strip(" |").split(" | ")[1:]
        assert len(cells) == 3 and all(c.count("±") == 2 for c in cells), r
    from rfmpose.inference.checkpoints import load_pose_model

    rows = [line for line in ratios.splitlines() if line.startswith("| `")]
    scorer = ["| `scorer`"] if load_pose_model(MODEL)[0].scorer is not None else []
    assert [r.split(" | ")[0] for r in rows] == ["| `box_fit`", *scorer, "| `oracle`"]
    assert all(len(r.strip(" |").split(" | ")[1:]) == 3 for r in rows)  # the default ρ = 0.2, 0.4, 0.6
    assert "Effect of RL refinement" not in text  # no --ppo: stage 1 only
    pipeline = text.split("### 0. The pipeline users get")[1].split("###")[0]
    assert "ρ = 0.3, `mode`, 1 refinement pass" in pipeline
    rows = [line for line in pipeline.splitlines() if line.startswith("| Flow")]
    assert [r.split(" | ")[1] for r in rows] == ["mean of all candidates", "`auto` (the default)", "`box_fit`"]
    capsys.readouterr()
