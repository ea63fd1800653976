"""Cloud filters: a clean cloud's estimate is unchanged, far outliers move it less than a bound."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rfmpose import PoseEstimator
from rfmpose.inference.filters import RadialTrim, repeat_kept


def object_cloud(tiny_world, index: int = 0) -> tuple[np.ndarray, str]:
    from rfmpose.categories import CATEGORIES
    from rfmpose.data.crops import build_cropset

    cs = build_cropset(tiny_world / "test", "synth", cache_dir=None, progress=False, verbose=False)
    return cs.cloud(index).astype(np.float64), CATEGORIES[int(cs.fields["category"][index])]


def with_far_outliers(cloud: np.ndarray, fraction: float, seed: int = 0) -> np.ndarray:
    """``cloud`` with ``fraction`` of its points replaced by points 1–3 m behind it (a wall that
    a bleeding mask reaches)."""
    rng = np.random.default_rng(seed)
    out = cloud.copy()
    idx = rng.choice(len(cloud), int(fraction * len(cloud)), replace=False)
    rays = out[idx] / np.linalg.norm(out[idx], axis=1, keepdims=True)
    out[idx] = out[idx] + rays * rng.uniform(1.0, 3.0, (len(idx), 1))
    return out


def test_repeat_kept_fills_with_kept_points_in_order():
    points = torch.arange(12.0).view(1, 4, 3)
    keep = torch.tensor([[True, False, True, False]])
    out = repeat_kept(points, keep)
    assert torch.equal(out[0], points[0, [0, 2, 0, 2]])
    assert torch.equal(repeat_kept(points, torch.zeros(1, 4, dtype=torch.bool)), points)


def test_trim_keeps_every_point_of_the_test_objects_and_drops_far_outliers(tiny_world):
    from rfmpose.data.crops import build_cropset

    cs = build_cropset(tiny_world / "test", "synth", cache_dir=None, progress=False, verbose=False)
    trim = RadialTrim()
    for i in range(len(cs)):
        cloud = torch.as_tensor(cs.cloud(i)[None].astype(np.float32))
        out, kept = trim(cloud)
        assert kept.item() > 0.97, f"object {i}: trim dropped {100 * (1 - kept.item()):.1f} % of a clean cloud"
        noisy = torch.as_tensor(with_far_outliers(cs.cloud(i), 0.1)[None].astype(np.float32))
        out, kept = trim(noisy)
        assert (out[0, :, 2] < cloud[0, :, 2].max() + 0.5).all(), f"object {i}: far points kept"


@pytest.fixture(scope="module")
def bundled():
    return {name: PoseEstimator.from_checkpoint(settings={"cloud_filter": name, "num_candidates": 20, "steps": 10})
            for name in ("none", "trim")}


def test_trim_leaves_a_clean_estimate_unchanged(bundled, tiny_world):
    cloud, category = object_cloud(tiny_world)
    a, b = bundled["none"].estimate(cloud, category), bundled["trim"].estimate(cloud, category)
    assert b["inlier_fraction"] == 1.0
    assert np.allclose(a["R"], b["R"], atol=1e-5) and np.allclose(a["t"], b["t"], atol=1e-6)


def test_far_outliers_move_the_trimmed_estimate_less_than_a_bound(bundled, tiny_world):
    cloud, category = object_cloud(tiny_world)
    noisy = with_far_outliers(cloud, 0.05)
    moved = {}
    for name, est in bundled.items():
        clean, dirty = est.estimate(cloud, category), est.estimate(noisy, category)
        moved[name] = float(np.linalg.norm(clean["t"] - dirty["t"]))
    assert moved["trim"] < 0.01, moved  # 1 cm
    assert moved["none"] > 3 * moved["trim"], moved  # the bound means something: unfiltered, they drag it
    assert bundled["trim"].estimate(noisy, category)["inlier_fraction"] < 0.97


def test_degenerate_inputs_stay_one_line_errors(bundled):
    from rfmpose.api import InputError

    rng = np.random.default_rng(0)
    scattered = rng.uniform([-3.0, -2.0, 0.5], [3.0, 2.0, 4.5], (500, 3))  # a mask over the whole room
    with pytest.raises(InputError, match="spans"):
        bundled["trim"].estimate(scattered, "mug")


def test_bad_trim_options_are_user_errors():
    from rfmpose.errors import UserError

    with pytest.raises(UserError, match="quantile"):
        RadialTrim(quantile=80)
