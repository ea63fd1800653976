"""NocsMAP: VOC AP by hand, per-threshold greedy matching, IoU filtering, ties, merging."""

import math

import numpy as np
import pytest
import torch

from rfmpose.geometry.rotations import rotation_about_y
from rfmpose.metrics.nocs_map import GENPOSE_DEGREES, GENPOSE_SHIFTS, NocsMAP, voc_ap

D = torch.float64
BOTTLE, BOWL, CAMERA, CAN, LAPTOP, MUG = range(6)
I3 = np.eye(3)
DI = {d: i for i, d in enumerate(GENPOSE_DEGREES)}
SI = {s: i for i, s in enumerate(GENPOSE_SHIFTS)}


def rot_x(deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def dets(items, sized=False):
    """items: (frame, category, score, R, t[, size])."""
    out = {
        "frame_id": [it[0] for it in items],
        "category": torch.tensor([it[1] for it in items], dtype=torch.long),
        "score": torch.tensor([it[2] for it in items], dtype=D),
        "R": torch.tensor(np.array([it[3] for it in items]), dtype=D).reshape(-1, 3, 3),
        "t": torch.tensor(np.array([it[4] for it in items]), dtype=D).reshape(-1, 3),
    }
    if sized:
        out["size"] = torch.tensor(np.array([it[5] for it in items]), dtype=D).reshape(-1, 3)
    return out


def gts(items, sized=False):
    """items: (frame, category, R, t, handle[, size])."""
    out = {
        "frame_id": [it[0] for it in items],
        "category": torch.tensor([it[1] for it in items], dtype=torch.long),
        "R": torch.tensor(np.array([it[2] for it in items]), dtype=D).reshape(-1, 3, 3),
        "t": torch.tensor(np.array([it[3] for it in items]), dtype=D).reshape(-1, 3),
        "handle_visible": torch.tensor([it[4] for it in items]),
    }
    if sized:
        out["size"] = torch.tensor(np.array([it[5] for it in items]), dtype=D).reshape(-1, 3)
    return out


def ap_at(res, c, d, s):
    return float(res["pose_ap"][c, DI[d], SI[s]])


def test_grid_is_genposes():
    assert GENPOSE_DEGREES == tuple(float(d) for d in range(46)) + (360.0,)
    assert len(GENPOSE_SHIFTS) == 22 and GENPOSE_SHIFTS[1] == 0.5 and GENPOSE_SHIFTS[-2] == 10.0
    assert GENPOSE_SHIFTS[-1] == 100.0


def test_voc_ap_by_hand():
    hits = np.array([True, False, True])
    scores = np.array([0.9, 0.8, 0.7])
    # precisions 1, 1/2, 2/3 → non-increasing from the right 1, 2/3, 2/3;
    # recall steps at ranks 1 and 3: AP = (1 + 2/3) / num_gt.
    assert abs(voc_ap(hits[:, None], scores, 3)[0] - (1 + 2 / 3) / 3) < 1e-9
    assert abs(voc_ap(hits[:, None], scores, 2)[0] - (1 + 2 / 3) / 2) < 1e-9
    # The order is by score, not by input order.
    assert abs(voc_ap(hits[::-1, None], scores[::-1], 2)[0] - (1 + 2 / 3) / 2) < 1e-9
    assert voc_ap(np.zeros((0, 1), bool), np.zeros(0), 2)[0] == 0.0
    assert np.isnan(voc_ap(hits[:, None], scores, 0)[0])


def test_missed_detection_without_and_with_sizes():
    size = [0.1, 0.1, 0.1]
    g = [("f0", CAMERA, I3, [0, 0, 0.5], True, size), ("f0", CAMERA, I3, [0.5, 0, 0.5], True, size)]
    p = [("f0", CAMERA, 0.9, I3, [0, 0, 0.5], size)]
    # No sizes: both ground truths count; one found at precision 1 → AP 1/2.
    m = NocsMAP()
    m.update(dets(p), gts([x[:5] for x in g]))
    res = m.compute()
    assert abs(ap_at(res, CAMERA, 5, 2) - 0.5) < 1e-6
    assert "iou_ap" not in res
    # Sizes: the missed ground truth matches nothing at IoU 0.1 and leaves the pose AP;
    # the IoU AP still counts it.
    m = NocsMAP()
    m.update(dets(p, sized=True), gts(g, sized=True))
    res = m.compute()
    assert abs(ap_at(res, CAMERA, 5, 2) - 1.0) < 1e-6
    np.testing.assert_allclose(res["iou_ap"][CAMERA].numpy(), [0.5, 0.5, 0.5], atol=1e-6)
    s = m.summary(res)
    assert abs(s["mean"]["IoU50"] - 0.5) < 1e-6 and abs(s["mean"]["5deg2cm"] - 1.0) < 1e-6


def test_unmatched_prediction_leaves_pose_ap_but_is_a_false_positive_for_iou():
    size = [0.1, 0.1, 0.1]
    g = [("f0", CAN, I3, [0, 0, 0.5], True, size)]
    p = [("f0", CAN, 0.95, I3, [1.0, 0, 0.5], size),  # far away: IoU 0, highest score
         ("f0", CAN, 0.5, I3, [0, 0, 0.5], size)]
    m = NocsMAP()
    m.update(dets(p, sized=True), gts(g, sized=True))
    res = m.compute()
    # Pose: the far prediction is dropped by use_matches_for_pose → AP 1.
    assert abs(ap_at(res, CAN, 5, 2) - 1.0) < 1e-6
    # IoU: ranks FP, TP → precision 0, 1/2 → AP = 1/2.
    assert abs(float(res["iou_ap"][CAN, 1]) - 0.5) < 1e-6
    # Without use_matches_for_pose the far one is a false positive in the pose AP too.
    m = NocsMAP(use_matches_for_pose=False)
    m.update(dets(p, sized=True), gts(g, sized=True))
    assert abs(ap_at(m.compute(), CAN, 5, 2) - 0.5) < 1e-6


def test_iou_match_is_strictly_above_threshold():
    one = [1.0, 1.0, 1.0]
    g = [("f0", CAMERA, I3, [0, 0, 0], True, one)]
    # Offset 0.5 in x: IoU exactly 1/3. Match threshold 1/3 → no match (strict >).
    p = [("f0", CAMERA, 0.9, I3, [0.5, 0, 0], one)]
    m = NocsMAP(match_iou=1 / 3, iou_thresholds=(1 / 3, 0.3))
    m.update(dets(p, sized=True), gts(g, sized=True))
    res = m.compute()
    np.testing.assert_allclose(res["iou_ap"][CAMERA].numpy(), [0.0, 1.0], atol=1e-9)
    assert int(res["num_gt"][CAMERA]) == 0  # nothing left for the pose AP
    assert np.isnan(res["mean_pose_ap"].numpy()).all()


def test_per_threshold_greedy_matching():
    # GTs A at x=0 and B at x=3 cm; p1 (0.9) at x=1 cm, p2 (0.8) at x=−1 cm.
    g = [("f0", LAPTOP, I3, [0, 0, 0], True), ("f0", LAPTOP, I3, [0.03, 0, 0], True)]
    p = [("f0", LAPTOP, 0.9, I3, [0.01, 0, 0]), ("f0", LAPTOP, 0.8, I3, [-0.01, 0, 0])]
    m = NocsMAP()
    m.update(dets(p), gts(g))
    res = m.compute()
    # 0.5 cm: no hit. 2 cm: p1 → A (1 cm, tried before B at 2 cm); p2: A taken,
    # B at 4 cm → miss.
    # 5 cm: p1 → A, p2 → B.
    assert ap_at(res, LAPTOP, 5, 0.5) == 0.0
    assert abs(ap_at(res, LAPTOP, 5, 1.0) - 0.5) < 1e-6
    assert abs(ap_at(res, LAPTOP, 5, 2.0) - 0.5) < 1e-6
    assert abs(ap_at(res, LAPTOP, 5, 4.0) - 1.0) < 1e-6
    assert abs(ap_at(res, LAPTOP, 0, 5.0) - 1.0) < 1e-6
    assert abs(float(res["mean_pose_ap"][DI[5], SI[2]]) - 0.5) < 1e-6  # only laptop present


def test_ties_in_score_keep_input_order():
    g = [("f0", CAMERA, I3, [0, 0, 0], True), ("f0", CAMERA, I3, [1.0, 0, 0], True)]
    hit = ("f0", CAMERA, 0.8, I3, [0, 0, 0])
    miss = ("f0", CAMERA, 0.8, I3, [1.5, 0, 0])
    a = NocsMAP()
    a.update(dets([hit, miss]), gts(g))
    b = NocsMAP()
    b.update(dets([miss, hit]), gts(g))
    # hit first: precisions 1, 1/2 → AP 1/2; miss first: 0, 1/2 → AP 1/4.
    assert abs(ap_at(a.compute(), CAMERA, 5, 2) - 0.5) < 1e-6
    assert abs(ap_at(b.compute(), CAMERA, 5, 2) - 0.25) < 1e-6


def test_symmetry_and_frames_and_classes():
    ry = rotation_about_y(torch.tensor(math.radians(60), dtype=D)).numpy()
    g = [("f0", MUG, I3, [0, 0, 0], False), ("f1", MUG, I3, [0, 0, 0], True),
         ("f1", BOWL, I3, [0, 0, 0], True)]
    p = [("f0", MUG, 0.9, ry, [0, 0, 0]),    # handle hidden → y-symmetric: 0° → hit
         ("f1", MUG, 0.8, ry, [0, 0, 0]),    # handle visible: 60° → miss below 60°
         ("f1", CAMERA, 0.7, I3, [0, 0, 0])]  # camera has no GT: AP NaN, left out
    m = NocsMAP()
    m.update(dets(p), gts(g))
    res = m.compute()
    # mug: ranks hit, miss with 2 GTs → AP 1/2 at 5°; bowl: no prediction → AP 0.
    assert abs(ap_at(res, MUG, 5, 2) - 0.5) < 1e-6
    assert abs(ap_at(res, MUG, 360, 2) - 1.0) < 1e-6  # sentinel: translation-only
    assert ap_at(res, BOWL, 5, 2) == 0.0
    assert np.isnan(ap_at(res, CAMERA, 5, 2))
    assert abs(float(res["mean_pose_ap"][DI[5], SI[2]]) - 0.25) < 1e-6
    assert res["num_gt"].tolist() == [0, 1, 0, 0, 0, 2]
    # A prediction never matches a GT of another frame.
    m = NocsMAP()
    m.update(dets([("f1", BOWL, 0.9, I3, [0, 0, 0])]), gts([("f0", BOWL, I3, [0, 0, 0], True)]))
    assert ap_at(m.compute(), BOWL, 45, 10) == 0.0


def test_all_correct_and_all_wrong():
    g = [(f"f{i}", c, I3, [0.1 * c, 0, 0.5], True) for i in range(3) for c in range(6)]
    good = [(f, c, 0.5, R, t) for f, c, R, t, _ in g]
    m = NocsMAP()
    m.update(dets(good), gts(g))
    np.testing.assert_allclose(m.compute()["mean_pose_ap"].numpy(), 1.0, atol=1e-9)
    bad = [(f, c, 0.5, rot_x(90), [t[0] + 0.5, 0, 0.5]) for f, c, R, t, _ in g]
    m = NocsMAP()
    m.update(dets(bad), gts(g))
    mean = m.compute()["mean_pose_ap"].numpy()
    np.testing.assert_allclose(mean[:-1, :-1], 0.0)
    assert mean[-1, -1] == 1.0  # 360° and 100 cm accept everything


def test_two_metric_objects_merged_equal_one():
    rng = np.random.default_rng(3)
    g, p = [], []
    for f in range(12):
        for c in rng.choice(6, size=3):
            t = rng.normal(size=3) * 0.2
            g.append((f"f{f}", int(c), I3, t, bool(rng.random() > 0.5), [0.1, 0.1, 0.1]))
            for _ in range(rng.integers(0, 3)):
                p.append((f"f{f}", int(c), float(rng.random()), rot_x(rng.uniform(0, 20)),
                          t + rng.normal(size=3) * 0.02, [0.1, 0.1, 0.12]))
    one = NocsMAP()
    one.update(dets(p, True), gts(g, True))
    first = [x for x in p if int(x[0][1:]) < 6], [x for x in g if int(x[0][1:]) < 6]
    second = [x for x in p if int(x[0][1:]) >= 6], [x for x in g if int(x[0][1:]) >= 6]
    a, b = NocsMAP(), NocsMAP()
    a.update(dets(first[0], True), gts(first[1], True))
    b.update(dets(second[0], True), gts(second[1], True))
    two = NocsMAP()
    two.update(dets(first[0], True), gts(first[1], True))
    two.update(dets(second[0], True), gts(second[1], True))
    a.merge_state(b)
    ref = one.compute()
    for other in (a.compute(), two.compute()):
        for key in ("pose_ap", "mean_pose_ap", "iou_ap", "mean_iou_ap", "num_gt"):
            np.testing.assert_allclose(other[key].numpy(), ref[key].numpy(), atol=1e-9)
    assert 0.0 < float(ref["mean_pose_ap"][DI[10], SI[5]]) < 1.0


def test_bad_inputs():
    m = NocsMAP()
    with pytest.raises(ValueError, match="size"):
        m.update(dets([("f", 0, 1.0, I3, [0, 0, 0], [1, 1, 1])], sized=True),
                 gts([("f", 0, I3, [0, 0, 0], True)]))
    with pytest.raises(ValueError, match="threshold"):
        m.update(dets([("f", 0, 1.0, I3, [0, 0, 0])]), gts([("f", 0, I3, [0, 0, 0], True)]))
        m.summary(thresholds=((7.5, 2),))
