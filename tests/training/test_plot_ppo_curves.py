"""tools/plot_ppo_curves.py: reward and validation curves from a PPO run's CSV."""

import csv

import pytest


def _write_csv(run, rows):
    (run / "csv").mkdir(parents=True)
    keys = sorted({k for r in rows for k in r})
    with (run / "csv" / "metrics.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def test_curves_are_read_against_updates_and_plotted(tmp_path, tool):
    tool = tool("plot_ppo_curves")
    rows = [{"step": 25 * u, "train/update": u, "train/reward_rot": 0.2 + 0.01 * u,
             "train/reward_trans": 0.9} for u in range(1, 9)]
    rows += [{"step": 100, "val/update": 4, "val/5deg2cm": 0.5, "val/10deg5cm": 0.7},
             {"step": 200, "val/update": 8, "val/5deg2cm": 0.55, "val/10deg5cm": 0.72}]
    _write_csv(tmp_path / "run", rows)
    curves = tool.read_curves(tmp_path / "run")
    assert curves["train/reward_rot"][0] == [float(u) for u in range(1, 9)]
    assert curves["train/reward_rot"][1][-1] == pytest.approx(0.28)
    assert curves["val/5deg2cm"] == ([4.0, 8.0], [0.5, 0.55])
    out = tool.plot(curves, tmp_path / "curves.png")
    assert out.stat().st_size > 5000


def test_a_folder_without_ppo_curves_is_refused(tmp_path, tool):
    tool = tool("plot_ppo_curves")
    with pytest.raises(SystemExit, match="not found"):
        tool.read_curves(tmp_path)
    _write_csv(tmp_path / "fm", [{"step": 1, "train/loss": 3.0}])
    with pytest.raises(SystemExit, match="no train/reward_rot"):
        tool.read_curves(tmp_path / "fm")
