"""``rfmpose calibrate`` end to end on a small world, and the confidence it gives every estimate
(``eval``'s predictions, metrics and figure; ``predict``'s JSON; the API)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from api_helpers import cloud
from rfmpose import PoseEstimator
from rfmpose.cli import main
from rfmpose.testing.fixtures import TINY_WORLD

FAST = ["sampling.num_candidates=8", "sampling.steps=5", "torch_threads=1"]


@pytest.fixture(scope="module")
def calibration_world(tmp_path_factory):
    """A world of other instances than the tiny world's test split, large enough to fit on."""
    from rfmpose.data.synth import generate_world

    root = tmp_path_factory.mktemp("calibration") / "world"
    return generate_world(root, seed=5, progress=False, **{**TINY_WORLD, "train_scenes": 0, "test_scenes": 8,
                                                            "seq_count": 0, "test_shapes": 2})


@pytest.fixture(scope="module")
def calibrated(calibration_world, tmp_path_factory):
    run = tmp_path_factory.mktemp("calibrate") / "run"
    assert main(["calibrate", f"data.root={calibration_world}", f"run_dir={run}", *FAST]) == 0
    return run


def test_calibrate_writes_a_checkpoint_that_carries_its_calibration(calibrated, fm_ckpt):
    report = json.loads((calibrated / "calibration.json").read_text())
    assert report["calibrator"]["fitted_on"]["objects"] >= 20
    assert 0 <= report["in_sample"]["ece"] <= 1 and (calibrated / "confidence.png").read_bytes()[:4] == b"\x89PNG"
    est = PoseEstimator.from_checkpoint(calibrated / "calibrated.ckpt", {"num_candidates": 8, "steps": 5})
    out = est.estimate(cloud(600, seed=3), "bowl")
    assert 0.0 <= out["confidence"] <= 1.0
    uncalibrated = PoseEstimator.from_checkpoint(fm_ckpt, {"num_candidates": 8, "steps": 5})
    assert "confidence" not in uncalibrated.estimate(cloud(600, seed=3), "bowl")


def test_eval_of_a_calibrated_model_rates_its_confidence(calibrated, tiny_world, tmp_path, capsys):
    run = tmp_path / "eval"
    assert main(["eval", f"ckpt={calibrated / 'calibrated.ckpt'}", f"data.root={tiny_world}", f"run_dir={run}",
                 *FAST]) == 0
    assert "Confidence (of a 5°5cm success): ECE" in capsys.readouterr().out
    metrics = json.loads((run / "metrics.json").read_text())["confidence"]
    assert {"ece", "auroc", "brier", "reliability", "coverage"} <= set(metrics)
    assert len(metrics["coverage"]) == 10 and metrics["coverage"][-1]["coverage"] == 1.0
    preds = [json.loads(x) for x in (run / "predictions.jsonl").read_text().splitlines()]
    conf = np.array([p["confidence"] for p in preds])
    ok = np.array([p["rot_err_deg"] <= 5 and p["trans_err_cm"] <= 5 for p in preds])
    assert ((conf >= 0) & (conf <= 1)).all()
    assert metrics["mean_confidence"] == pytest.approx(conf.mean()) and metrics["success_rate"] == pytest.approx(ok.mean())
    assert (run / "confidence.png").is_file()


def test_predict_with_a_calibrated_model_writes_the_confidence(calibrated, tmp_path):
    src, dst = tmp_path / "cloud.npy", tmp_path / "out.json"
    np.save(src, cloud(500, seed=4))
    assert main(["predict", "--ckpt", str(calibrated / "calibrated.ckpt"), "--input", str(src), "--category", "can",
                 "--output", str(dst), *FAST[:2]]) == 0
    (entry,) = json.loads(dst.read_text())
    assert 0.0 <= entry["confidence"] <= 1.0


def test_a_model_that_never_succeeds_cannot_be_calibrated_and_nothing_is_written(fm_ckpt, calibration_world,
                                                                                 tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["calibrate", f"ckpt={fm_ckpt}", f"data.root={calibration_world}", f"run_dir={run}", *FAST]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "both successes and failures" in err[-1]
    assert not (run / "calibrated.ckpt").exists() and not (run / "calibration.json").exists()


def test_a_checkpoint_with_a_broken_calibration_is_refused(calibrated, tmp_path):
    import torch

    from rfmpose.errors import UserError

    data = torch.load(calibrated / "calibrated.ckpt", weights_only=True)
    data["rfmpose"]["confidence"]["weights"] = [0.0, 1.0]
    bad = tmp_path / "bad.ckpt"
    torch.save(data, bad)
    with pytest.raises(UserError, match="bad.ckpt: its confidence calibration has"):
        PoseEstimator.from_checkpoint(bad)


def test_calibrate_pools_the_worlds_of_calibrate_also(calibration_world, tiny_world, calibrated, tmp_path, capsys):
    run = tmp_path / "pooled"
    assert main(["calibrate", f"data.root={calibration_world}", f"calibrate.also=[{tiny_world}]", f"run_dir={run}",
                 *FAST]) == 0
    fitted = json.loads((run / "calibration.json").read_text())["calibrator"]["fitted_on"]
    alone = json.loads((calibrated / "calibration.json").read_text())["calibrator"]["fitted_on"]
    tiny_test = json.loads((tiny_world / "world.json").read_text())["labelled_instances"]["test"]
    assert fitted["data_root"] == f"{calibration_world} + {tiny_world}"
    assert alone["objects"] < fitted["objects"] <= alone["objects"] + tiny_test


@pytest.mark.parametrize("also, message", [("calibrate.also=nowhere", "expected a list of data roots"),
                                           ("calibrate.also=[/no/such/world]", "/no/such/world is not a folder")])
def test_a_bad_calibrate_also_is_a_one_line_error_before_any_work(also, message, calibration_world, tmp_path,
                                                                   capsys):
    run = tmp_path / "run"
    assert main(["calibrate", f"data.root={calibration_world}", also, f"run_dir={run}", *FAST]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and not run.exists()
