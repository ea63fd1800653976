"""The per-estimate confidence: its candidate features, the calibrator and its metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rfmpose.categories import CATEGORIES
from rfmpose.errors import UserError
from rfmpose.geometry.rotations import perturb_rotation
from rfmpose.inference.confidence import (FEATURES, Calibrator, auroc, calibration_metrics, confidence_features,
                                          reliability_figure)

CAMERA, BOTTLE = CATEGORIES.index("camera"), CATEGORIES.index("bottle")


def _about_y(deg: float) -> torch.Tensor:
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _features(cands_R, cands_t, category, keep=None):
    b, k = cands_R.shape[:2]
    keep = torch.ones(b, k) if keep is None else keep
    return confidence_features(cands_R, cands_t, keep, torch.eye(3).expand(b, 3, 3), torch.zeros(b, 3),
                               torch.full((b,), category), torch.full((b,), 0.9))


def test_candidates_on_the_estimate_have_no_spread_and_all_the_mass():
    f = _features(torch.eye(3).expand(1, 8, 3, 3), torch.zeros(1, 8, 3), CAMERA)
    assert f.shape == (1, len(FEATURES))
    spread, axis, trans, mode, success, tail, inliers, outside, outside_share = f[0].tolist()
    assert spread == axis == tail == outside_share == 0.0
    assert trans == outside == pytest.approx(math.log(0.05))
    assert mode == success == 1.0 and inliers == pytest.approx(0.9)


def test_points_outside_the_estimated_box_are_measured():
    points = torch.zeros(1, 4, 3)
    points[0, :2, 0] = 0.3  # 30 cm out along x, two of four points
    f = confidence_features(torch.eye(3).expand(1, 2, 3, 3), torch.zeros(1, 2, 3), torch.ones(1, 2), torch.eye(3)[None],
                            torch.zeros(1, 3), torch.tensor([CAMERA]), torch.ones(1), points, torch.full((1, 3), 0.1))
    assert f[0, 8] == pytest.approx(0.5)
    inside_half = 0.5 * 0.1 * 1.2
    assert f[0, 7] == pytest.approx(math.log(0.05 + 100 * (0.3 - inside_half) / 2), rel=1e-4)


def test_turns_about_the_symmetry_axis_count_for_a_camera_not_for_a_bottle():
    turns = torch.stack([_about_y(d) for d in (0, 30, 60, 90, 120, 150, 180, 210)])[None]
    camera, bottle = _features(turns, torch.zeros(1, 8, 3), CAMERA), _features(turns, torch.zeros(1, 8, 3), BOTTLE)
    assert camera[0, 0] > math.log1p(60) and camera[0, 3] < 0.2
    assert bottle[0, 0] == pytest.approx(0.0, abs=1e-3) and bottle[0, 3] == 1.0
    assert camera[0, 1] == pytest.approx(0.0, abs=1e-3)  # the y-axes all agree


def test_only_the_kept_candidates_make_the_spread():
    g = torch.Generator().manual_seed(0)
    cands = torch.cat([torch.eye(3).expand(3, 3, 3), perturb_rotation(torch.eye(3).expand(5, 3, 3), 90.0, generator=g)])
    keep = torch.tensor([[1.0] * 3 + [0.0] * 5])
    kept_only = _features(cands[None], torch.zeros(1, 8, 3), CAMERA, keep)
    everything = _features(cands[None], torch.zeros(1, 8, 3), CAMERA)
    assert kept_only[0, 0] == 0.0 and everything[0, 0] > 0.0
    assert kept_only[0, 4] == everything[0, 4] == pytest.approx(3 / 8)  # the masses count all K


def _synthetic(n=600, seed=0):
    """Features whose first column decides success, as a spread does."""
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(n, len(FEATURES)))
    cat = torch.as_tensor(rng.integers(0, len(CATEGORIES), n))
    p = 1 / (1 + np.exp(3 * f[:, 0]))
    y = torch.as_tensor(rng.random(n) < p)
    return torch.as_tensor(f, dtype=torch.float32), cat, y, p


def test_the_fitted_calibrator_is_calibrated_and_ranks_by_the_deciding_feature():
    f, cat, y, p = _synthetic()
    cal = Calibrator.fit(f, cat, y)
    conf = cal(f, cat)
    assert conf.dtype == torch.float32 and ((conf >= 0) & (conf <= 1)).all()
    held_f, held_cat, held_y, held_p = _synthetic(seed=1)
    m = calibration_metrics(cal(held_f, held_cat).tolist(), held_y.numpy())
    assert m["ece"] < 0.08 and m["auroc"] > 0.8
    assert np.corrcoef(cal(held_f, held_cat).numpy(), held_p)[0, 1] > 0.9


def test_a_calibrator_survives_its_plain_data_and_refuses_foreign_data():
    f, cat, y, _ = _synthetic()
    cal = Calibrator.fit(f, cat, y, fitted_on={"objects": 600})
    again = Calibrator.from_dict(cal.as_dict())
    assert torch.equal(again(f, cat), cal(f, cat)) and again.fitted_on == {"objects": 600}
    bad = cal.as_dict()
    bad["features"] = ["spread"]
    with pytest.raises(UserError, match="other features"):
        Calibrator.from_dict(bad, "x.ckpt")
    short = {**cal.as_dict(), "weights": [0.0]}
    with pytest.raises(UserError, match="weights"):
        Calibrator.from_dict(short, "x.ckpt")
    with pytest.raises(UserError, match="not a mapping"):
        Calibrator.from_dict([1, 2], "x.ckpt")


def test_fitting_needs_successes_and_failures():
    f, cat, _, _ = _synthetic(50)
    with pytest.raises(UserError, match="both successes and failures"):
        Calibrator.fit(f, cat, torch.ones(50, dtype=torch.bool))


def test_metrics_of_perfect_and_of_useless_confidences():
    y = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, 0], bool)
    sharp = calibration_metrics(y.astype(float), y)
    assert sharp["ece"] == 0.0 and sharp["auroc"] == 1.0 and sharp["brier"] == 0.0
    assert sharp["coverage"][2]["success_rate"] == 1.0 and sharp["coverage"][-1]["success_rate"] == 0.3
    flat = calibration_metrics(np.full(10, 0.9), y)
    assert flat["ece"] == pytest.approx(0.6) and flat["auroc"] == 0.5
    assert math.isnan(auroc([0.1, 0.2], [True, True]))
    assert reliability_figure(sharp, "t")[:8] == b"\x89PNG\r\n\x1a\n"
