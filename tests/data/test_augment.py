import math

import pytest
import torch

from rfmpose.data.augment import Augment, build_augment
from rfmpose.errors import UserError


def _sample(category=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor([0.12, 0.08, 0.10])
    q = torch.randn(4, generator=g)
    q = q / q.norm()
    w, x, y, z = q.tolist()
    R = torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    t = torch.tensor([0.05, -0.02, 0.7])
    p_obj = (torch.rand(512, 3, generator=g) - 0.5) * size
    p_obj[:8] = torch.tensor([[sx, sy, sz] for sx in (-.5, .5) for sy in (-.5, .5) for sz in (-.5, .5)]) * size
    return {"points": p_obj @ R.T + t, "R": R, "t": t, "size": size,
            "scale": size.norm(), "category": torch.tensor(category)}


def _in_box(s, tol):
    p_obj = (s["points"] - s["t"]) @ s["R"]
    return bool((p_obj.abs() <= s["size"] / 2 + tol).all())


@pytest.mark.parametrize("seed", range(5))
def test_pose_consistency(seed):
    aug = Augment(rot_deg=30, scale_range=(0.7, 1.3), jitter_std=0.002, jitter_clip=0.004,
                  shift_std=0.02, generator=torch.Generator().manual_seed(seed))
    s = _sample(seed=seed)
    a = aug(s)
    assert _in_box(a, tol=0.004 * 3**0.5 + 1e-5)  # clipped per camera axis
    # the corners stay at the corners: the box is tight
    p_obj = (a["points"][:8] - a["t"]) @ a["R"]
    assert torch.allclose(p_obj.abs(), a["size"].expand(8, 3) / 2, atol=0.0071)
    R = a["R"]
    assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-5) and torch.det(R) > 0
    assert float(a["scale"]) == pytest.approx(float(a["size"].norm()), rel=1e-5)
    assert not torch.allclose(a["points"], s["points"])
    ang = math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(R @ s["R"].T)) - 1) / 2))))
    assert ang <= 30 + 1e-3


def test_wrong_labels_are_detected():
    """The consistency check above can fail: scaling points without updating size does."""
    s = _sample()
    s["points"] = (s["points"] - s["t"]) * 1.3 + s["t"]
    assert not _in_box(s, tol=0.004)


def test_symmetric_category_keeps_round_scaling():
    for seed in range(5):
        a = Augment(rot_deg=0, jitter_std=0, generator=torch.Generator().manual_seed(seed))(
            _sample(category=0, seed=seed))
        ratio = a["size"] / torch.tensor([0.12, 0.08, 0.10])
        assert ratio[0] == pytest.approx(float(ratio[2]))


def test_disabled_and_config():
    s = _sample()
    assert Augment(enabled=False)(s) is s
    assert build_augment(None) is None and build_augment({"enabled": False}) is None
    assert isinstance(build_augment({"rot_deg": 5}), Augment)
    with pytest.raises(UserError, match="rot_dg"):
        build_augment({"rot_dg": 5})


@pytest.mark.parametrize("seed", range(4))
def test_truncation_cuts_at_a_plane_through_the_camera_keeping_its_share_and_the_labels(seed):
    s = _sample(seed=seed)
    s["points"] = s["points"] + torch.randn(len(s["points"]), 3, generator=torch.Generator().manual_seed(seed)) * 0.03
    aug = Augment(rot_deg=0, scale_range=(1, 1), jitter_std=0, truncate_prob=1.0, truncate_keep=(0.5, 0.5),
                  generator=torch.Generator().manual_seed(seed))
    a = aug(s)
    assert a["points"].shape == s["points"].shape
    for key in ("R", "t", "size"):
        assert torch.equal(a[key], s[key])
    kept = {tuple(x) for x in a["points"].tolist()}
    assert kept <= {tuple(x) for x in s["points"].tolist()}  # a subset, resampled to the count
    out = a["points"]
    shares = []  # per image edge: the share of the cloud on the kept side of the output's extreme
    for axis in (0, 1):
        for sign in (1, -1):
            ratio, ratio_out = sign * s["points"][:, axis] / s["points"][:, 2], sign * out[:, axis] / out[:, 2]
            shares.append(float((ratio <= ratio_out.max()).float().mean()))
    assert min(shares) == pytest.approx(0.5, abs=0.01)  # one edge cut half the cloud away
    assert sorted(shares)[1] > 0.6  # the other three did not


def test_truncation_options_are_checked():
    assert Augment().truncate_prob == 0.0  # off by default
    with pytest.raises(UserError, match=r"data.augment: truncate_keep=\[0.0, 0.5\]; expected 0 < lo <= hi <= 1"):
        build_augment({"truncate_keep": [0.0, 0.5]})
    assert build_augment({"truncate_prob": 0.3, "truncate_keep": [0.4, 0.9]}).truncate_prob == 0.3
