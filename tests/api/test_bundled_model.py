"""The bundled default model from a plain install: the two-line API and ``rfmpose predict``
without a checkpoint, sizes included (it has a size head)."""

from __future__ import annotations

import json

import numpy as np

from api_helpers import cloud
from rfmpose import PoseEstimator
from rfmpose.cli import main


def test_two_line_api_on_the_bundled_model_returns_a_pose_and_a_size():
    est = PoseEstimator.from_checkpoint(settings={"num_candidates": 8, "steps": 5}, seed=0)
    out = est.estimate(cloud(700, seed=1), "can")
    R, t, size = np.asarray(out["R"]), np.asarray(out["t"]), np.asarray(out["size"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0
    assert t.shape == (3,) and np.isfinite(t).all()
    assert size.shape == (3,) and (size > 0.005).all() and (size < 2.0).all()


def test_predict_without_ckpt_writes_sizes(tmp_path):
    src, dst = tmp_path / "cloud.npy", tmp_path / "out.json"
    np.save(src, cloud(400, seed=2))
    assert main(["predict", "--input", str(src), "--category", "mug", "--output", str(dst),
                 "sampling.num_candidates=8", "sampling.steps=5"]) == 0
    (entry,) = json.loads(dst.read_text())
    assert entry["category"] == "mug" and len(entry["size"]) == 3 and min(entry["size"]) > 0


def test_the_bundled_model_gives_every_estimate_a_confidence():
    est = PoseEstimator.from_checkpoint(settings={"num_candidates": 8, "steps": 5}, seed=0)
    out = est.estimate(cloud(700, seed=1), "can")
    assert 0.0 <= out["confidence"] <= 1.0
    assert est.model.confidence.fitted_on["objects"] >= 1000  # fitted on the calibration world
