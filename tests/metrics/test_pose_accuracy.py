"""PoseAccuracy: hand cases, a randomised count against numpy, state merging."""

import math

import numpy as np
import pytest
import torch

from rfmpose.geometry.rotations import random_rotation, rotation_about_y
from rfmpose.metrics.pose_accuracy import PoseAccuracy
from rfmpose.metrics.tracking import TrackingMetrics

D = torch.float64
BOTTLE, BOWL, CAMERA, CAN, LAPTOP, MUG = range(6)


def rot_x(deg):
    a = torch.tensor(math.radians(deg), dtype=D)
    c, s = torch.cos(a), torch.sin(a)
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=D)


def batch(rots_pred, ts_pred, cats, handles=None):
    n = len(cats)
    preds = {"R": torch.stack(rots_pred), "t": torch.tensor(ts_pred, dtype=D)}
    target = {
        "R": torch.eye(3, dtype=D).expand(n, 3, 3),
        "t": torch.zeros(n, 3, dtype=D),
        "category": torch.tensor(cats),
        "handle_visible": torch.tensor(handles if handles is not None else [True] * n),
    }
    return preds, target


def test_hand_case_per_category_and_mean():
    # camera: 3° 1 cm (all four), 7° 3 cm (10°5cm only), mug handle hidden 30° about y,
    # 1 cm (y-symmetric → 0°, all four), laptop 20° (none).
    preds, target = batch(
        [rot_x(3), rot_x(7), rotation_about_y(torch.tensor(math.radians(30), dtype=D)), rot_x(20)],
        [[0, 0, 0.01], [0, 0.03, 0], [0.01, 0, 0], [0, 0, 0]],
        [CAMERA, CAMERA, MUG, LAPTOP],
        [True, True, False, True],
    )
    m = PoseAccuracy()
    m.update(preds, target)
    res = m.compute()
    acc = res["acc"].numpy()
    np.testing.assert_allclose(acc[CAMERA], [0.5, 0.5, 0.5, 1.0], atol=1e-6)
    np.testing.assert_allclose(acc[MUG], [1, 1, 1, 1], atol=1e-6)
    np.testing.assert_allclose(acc[LAPTOP], [0, 0, 0, 0], atol=1e-6)
    assert np.isnan(acc[BOTTLE]).all()
    # Unweighted mean over the 3 classes present.
    np.testing.assert_allclose(res["mean_acc"].numpy(), [0.5, 0.5, 0.5, 2 / 3], atol=1e-6)
    assert res["count"].tolist() == [0, 0, 2, 0, 1, 1]
    assert abs(float(res["rot_err"][CAMERA]) - 5.0) < 1e-6
    assert abs(float(res["trans_err"][CAMERA]) - 2.0) < 1e-6
    assert abs(float(res["rot_err"][MUG])) < 1e-6
    assert abs(float(res["mean_rot_err"]) - (5.0 + 0.0 + 20.0) / 3) < 1e-6
    s = m.summary()
    assert abs(s["mean"]["10deg5cm"] - 2 / 3) < 1e-6
    assert s["per_category"]["camera"]["count"] == 2


def test_thresholds_inclusive_and_strict():
    # Errors exactly at 5° and 2 cm count with <= and not with strict <.
    preds = {"rot_err": torch.tensor([5.0, 5.0, 10.0]), "trans_err": torch.tensor([2.0, 5.0, 5.0])}
    target = {"category": torch.tensor([CAMERA, CAMERA, CAMERA])}
    m = PoseAccuracy()
    m.update(preds, target)
    np.testing.assert_allclose(m.compute()["acc"][CAMERA].numpy(), [1 / 3, 2 / 3, 1 / 3, 1.0])
    strict = PoseAccuracy(strict=True)
    strict.update(preds, target)
    # only (5°, 2 cm) is strictly inside 10°5cm
    np.testing.assert_allclose(strict.compute()["acc"][CAMERA].numpy(), [0, 0, 0, 1 / 3])
    loose = PoseAccuracy(strict=True, thresholds=((5.0001, 2.0001), (10.0001, 5.0001)))
    loose.update(preds, target)
    np.testing.assert_allclose(loose.compute()["acc"][CAMERA].numpy(), [1 / 3, 1.0])


def test_all_correct_and_all_wrong():
    n = 6
    ok = PoseAccuracy()
    ok.update(*batch([torch.eye(3, dtype=D)] * n, [[0, 0, 0]] * n, list(range(6))))
    np.testing.assert_allclose(ok.compute()["mean_acc"].numpy(), [1, 1, 1, 1])
    bad = PoseAccuracy()
    bad.update(*batch([rot_x(90)] * n, [[0.5, 0, 0]] * n, list(range(6)), [True] * n))
    res = bad.compute()
    np.testing.assert_allclose(res["acc"].numpy(), np.zeros((6, 4)))
    np.testing.assert_allclose(res["mean_trans_err"].numpy(), 50.0, atol=1e-9)


def random_batch(n, seed):
    g = torch.Generator().manual_seed(seed)
    gt = random_rotation(n, dtype=D, generator=g)
    # small perturbations so that errors straddle the thresholds
    angle = torch.rand(n, generator=g, dtype=D) * math.radians(15)
    axis = torch.randn(n, 3, generator=g, dtype=D)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    from rfmpose.geometry.rotations import axis_angle_to_matrix

    pred = axis_angle_to_matrix(axis * angle[:, None]) @ gt
    t_gt = torch.randn(n, 3, generator=g, dtype=D) * 0.2
    t_pred = t_gt + torch.randn(n, 3, generator=g, dtype=D) * 0.025
    cat = torch.randint(0, 6, (n,), generator=g)
    handle = torch.rand(n, generator=g) > 0.5
    preds = {"R": pred, "t": t_pred}
    target = {"R": gt, "t": t_gt, "category": cat, "handle_visible": handle}
    return preds, target


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_randomised_accuracy_equals_direct_numpy_count(seed):
    preds, target = random_batch(300, seed)
    m = PoseAccuracy()
    m.update(preds, target)
    res = m.compute()
    # Direct count with numpy, errors recomputed independently of the metric.
    R_p, R_g = preds["R"].numpy(), target["R"].numpy()
    cat = target["category"].numpy()
    hv = target["handle_visible"].numpy()
    sym = np.isin(cat, [BOTTLE, BOWL, CAN]) | ((cat == MUG) & ~hv)
    tr = np.einsum("nij,nij->n", R_p, R_g)
    geo = np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))
    ydot = np.einsum("ni,ni->n", R_p[:, :, 1], R_g[:, :, 1])
    yang = np.degrees(np.arccos(np.clip(ydot, -1, 1)))
    rot = np.where(sym, yang, geo)
    shift = np.linalg.norm(preds["t"].numpy() - target["t"].numpy(), axis=1) * 100
    present = []
    for c in range(6):
        sel = cat == c
        if not sel.any():
            continue
        present.append(c)
        for k, (d, s) in enumerate([(5, 2), (5, 5), (10, 2), (10, 5)]):
            expected = np.mean((rot[sel] <= d) & (shift[sel] <= s))
            assert abs(float(res["acc"][c, k]) - expected) < 1e-6
        assert abs(float(res["rot_err"][c]) - rot[sel].mean()) < 1e-6
    np.testing.assert_allclose(res["mean_acc"].numpy(), res["acc"].numpy()[present].mean(0),
                               atol=1e-9)
    assert 0.0 < float(res["mean_acc"][3]) < 1.0  # the thresholds are exercised


def split(d, idx):
    return {k: v[idx] for k, v in d.items()}


def test_two_update_streams_equal_one_stream_and_merge_state():
    preds, target = random_batch(200, 7)
    a, b = torch.arange(0, 83), torch.arange(83, 200)
    one = PoseAccuracy()
    one.update(preds, target)
    expected = one.compute()

    two = PoseAccuracy()
    two.update(split(preds, a), split(target, a))
    two.update(split(preds, b), split(target, b))
    got = two.compute()

    m1, m2 = PoseAccuracy(), PoseAccuracy()
    m1.update(split(preds, a), split(target, a))
    m2.update(split(preds, b), split(target, b))
    # What DDP's sum reduction does: the states summed.
    summed = {k: getattr(m1, k) + getattr(m2, k) for k in m1._defaults}
    m1.merge_state(m2)
    merged = m1.compute()
    for key in expected:
        np.testing.assert_allclose(got[key].numpy(), expected[key].numpy(), atol=1e-9)
        np.testing.assert_allclose(merged[key].numpy(), expected[key].numpy(), atol=1e-9)
    for k, v in summed.items():
        ref = getattr(one, k)
        if v.dtype.is_floating_point:
            assert torch.allclose(v, ref, rtol=0, atol=1e-9)
        else:
            assert torch.equal(v, ref)
    assert all(m1._reductions[k] is not None for k in m1._defaults)


def test_precomputed_errors_path_and_bad_input():
    m = PoseAccuracy()
    m.update({"rot_err": torch.tensor([4.0, 12.0]), "trans_err": torch.tensor([1.0, 1.0])},
             {"category": torch.tensor([CAMERA, CAMERA])})
    assert m.compute()["acc"][CAMERA].tolist() == [0.5, 0.5, 0.5, 0.5]
    with pytest.raises(ValueError, match="out of range"):
        m.update({"rot_err": torch.tensor([1.0]), "trans_err": torch.tensor([1.0])},
                 {"category": torch.tensor([6])})


def test_tracking_metrics():
    preds, target = batch([rot_x(3), rot_x(8), torch.eye(3, dtype=D)],
                          [[0, 0, 0.01], [0, 0, 0.01], [0, 0.06, 0]], [CAMERA, CAMERA, BOWL])
    m = TrackingMetrics()
    m.update(preds, target)
    res = m.compute()
    assert abs(float(res["rot_err"][CAMERA]) - 5.5) < 1e-6
    assert abs(float(res["trans_err"][BOWL]) - 6.0) < 1e-6
    assert res["acc_5deg5cm"][CAMERA].item() == 0.5 and res["acc_5deg5cm"][BOWL].item() == 0.0
    assert abs(float(res["mean_acc_5deg5cm"]) - 0.25) < 1e-6
    assert abs(float(res["mean_rot_err"]) - 2.75) < 1e-6
    s = m.summary()
    assert s["per_category"]["camera"]["count"] == 2 and abs(s["mean"]["trans_err"] - 3.5) < 1e-6
