"""NocsMAP against a line-by-line numpy port of the NOCS evaluation loops (compute_3d_matches,
compute_RT_overlaps, compute_match_from_degree_cm, compute_ap_from_matches_scores), with
CATRE's IoU fix and with the NOCS code's own IoU (``iou_form="nocs"``), on random scenes with
distinct scores."""

import pytest

import math

import numpy as np
import torch

from rfmpose.metrics.nocs_map import NocsMAP

SYNSET = ["bottle", "bowl", "camera", "can", "laptop", "mug"]


def ref_iou(RT_1, RT_2, s1, s2, handle, cls, axis=1):
    def bbox(s):
        x, y, z = s / 2
        return np.array([[x, y, z], [x, y, -z], [-x, y, z], [-x, y, -z], [x, -y, z],
                         [x, -y, -z], [-x, -y, z], [-x, -y, -z]]).T  # (3, 8)

    def transform(c, RT):
        h = np.vstack([c, np.ones((1, c.shape[1]))])
        return (RT @ h)[:3]

    def asym(RT_1, RT_2):
        b1 = transform(bbox(s1), RT_1)
        b2 = transform(bbox(s2), RT_2)
        # axis=1, CATRE: per camera axis; axis=0, the NOCS code: per corner, over its coordinates
        b1_max, b1_min = b1.max(axis=axis), b1.min(axis=axis)
        b2_max, b2_min = b2.max(axis=axis), b2.min(axis=axis)
        lo, hi = np.maximum(b1_min, b2_min), np.minimum(b1_max, b2_max)
        inter = 0.0 if np.amin(hi - lo) < 0 else np.prod(hi - lo)
        union = np.prod(b1_max - b1_min) + np.prod(b2_max - b2_min) - inter
        return inter / union

    sym = cls in ("bottle", "bowl", "can") or (cls == "mug" and not handle)
    if not sym:
        return asym(RT_1, RT_2)
    best = 0.0
    for i in range(20):
        th = 2 * math.pi * i / 20
        ry = np.array([[math.cos(th), 0, math.sin(th), 0], [0, 1, 0, 0],
                       [-math.sin(th), 0, math.cos(th), 0], [0, 0, 0, 1]])
        best = max(best, asym(RT_1 @ ry, RT_2))
    return best


def ref_degree_cm(RT_1, RT_2, cls, handle):
    R1, R2 = RT_1[:3, :3] / np.cbrt(np.linalg.det(RT_1[:3, :3])), RT_2[:3, :3] / np.cbrt(
        np.linalg.det(RT_2[:3, :3]))
    T1, T2 = RT_1[:3, 3], RT_2[:3, 3]
    if cls in ("bottle", "can", "bowl") or (cls == "mug" and handle == 0):
        y = np.array([0, 1, 0])
        y1, y2 = R1 @ y, R2 @ y
        theta = np.arccos(np.clip(y1.dot(y2) / (np.linalg.norm(y1) * np.linalg.norm(y2)), -1, 1))
    else:
        R = R1 @ R2.T
        theta = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    return np.array([theta * 180 / np.pi, np.linalg.norm(T1 - T2) * 100])


def ref_ap(pred_match, pred_scores, gt_match):
    idx = np.argsort(pred_scores)[::-1]
    pred_match = pred_match[idx]
    precisions = np.cumsum(pred_match > -1) / (np.arange(len(pred_match)) + 1)
    recalls = np.cumsum(pred_match > -1).astype(np.float32) / len(gt_match)
    precisions = np.concatenate([[0], precisions, [0]])
    recalls = np.concatenate([[0], recalls, [1]])
    for i in range(len(precisions) - 2, -1, -1):
        precisions[i] = np.maximum(precisions[i], precisions[i + 1])
    indices = np.where(recalls[:-1] != recalls[1:])[0] + 1
    return np.sum((recalls[indices] - recalls[indices - 1]) * precisions[indices])


def reference(frames, degrees, shifts, iou_thres, axis=1):
    """frames: list of dicts of per-frame arrays (gt_*, pred_*); returns pose_aps, iou_aps."""
    C = 6
    pose_pm = {c: np.zeros((len(degrees), len(shifts), 0)) for c in range(C)}
    pose_ps = {c: np.zeros((len(degrees), len(shifts), 0)) for c in range(C)}
    pose_gm = {c: np.zeros((len(degrees), len(shifts), 0)) for c in range(C)}
    iou_pm = {c: np.zeros((len(iou_thres), 0)) for c in range(C)}
    iou_ps = {c: np.zeros((len(iou_thres), 0)) for c in range(C)}
    iou_gm = {c: np.zeros((len(iou_thres), 0)) for c in range(C)}
    for fr in frames:
        for c in range(C):
            gsel = fr["gt_cls"] == c
            psel = fr["pred_cls"] == c
            g_RT, g_s, g_h = fr["gt_RT"][gsel], fr["gt_size"][gsel], fr["gt_handle"][gsel]
            p_RT, p_s, p_sc = fr["pred_RT"][psel], fr["pred_size"][psel], fr["pred_score"][psel]
            order = np.argsort(p_sc)[::-1]
            p_RT, p_s, p_sc = p_RT[order], p_s[order], p_sc[order]
            n_p, n_g = len(p_RT), len(g_RT)
            ov = np.zeros((n_p, n_g))
            for i in range(n_p):
                for j in range(n_g):
                    ov[i, j] = ref_iou(p_RT[i], g_RT[j], p_s[i], g_s[j], g_h[j], SYNSET[c], axis)
            thr_all = list(iou_thres) + [0.1]
            pm = -np.ones((len(thr_all), n_p))
            gm = -np.ones((len(thr_all), n_g))
            for s, th in enumerate(thr_all):
                for i in range(n_p):
                    for j in np.argsort(ov[i])[::-1]:
                        if gm[s, j] > -1:
                            continue
                        if ov[i, j] < th:
                            break
                        if ov[i, j] > th:
                            gm[s, j] = i
                            pm[s, i] = j
                            break
            k = len(iou_thres)
            iou_pm[c] = np.concatenate([iou_pm[c], pm[:k]], -1)
            iou_ps[c] = np.concatenate([iou_ps[c], np.tile(p_sc, (k, 1))], -1)
            iou_gm[c] = np.concatenate([iou_gm[c], gm[:k]], -1)
            keep_p, keep_g = pm[-1] > -1, gm[-1] > -1
            p_RT2, p_sc2 = p_RT[keep_p], p_sc[keep_p]
            g_RT2, g_h2 = g_RT[keep_g], g_h[keep_g]
            n_p, n_g = len(p_RT2), len(g_RT2)
            ovp = np.zeros((n_p, n_g, 2))
            for i in range(n_p):
                for j in range(n_g):
                    ovp[i, j] = ref_degree_cm(p_RT2[i], g_RT2[j], SYNSET[c], g_h2[j])
            pmp = -np.ones((len(degrees), len(shifts), n_p))
            gmp = -np.ones((len(degrees), len(shifts), n_g))
            if n_p and n_g:
                for d, dt in enumerate(degrees):
                    for s, st in enumerate(shifts):
                        for i in range(n_p):
                            for j in np.argsort(np.sum(ovp[i], -1)):
                                if gmp[d, s, j] > -1:
                                    continue
                                if ovp[i, j, 0] > dt or ovp[i, j, 1] > st:
                                    continue
                                gmp[d, s, j] = i
                                pmp[d, s, i] = j
                                break
            pose_pm[c] = np.concatenate([pose_pm[c], pmp], -1)
            pose_ps[c] = np.concatenate(
                [pose_ps[c], np.tile(p_sc2, (len(degrees), len(shifts), 1))], -1)
            pose_gm[c] = np.concatenate([pose_gm[c], gmp], -1)
    pose_aps = np.zeros((C, len(degrees), len(shifts)))
    iou_aps = np.zeros((C, len(iou_thres)))
    with np.errstate(invalid="ignore", divide="ignore"):
        for c in range(C):
            for s in range(len(iou_thres)):
                iou_aps[c, s] = ref_ap(iou_pm[c][s], iou_ps[c][s], iou_gm[c][s])
            for d in range(len(degrees)):
                for s in range(len(shifts)):
                    pose_aps[c, d, s] = ref_ap(pose_pm[c][d, s], pose_ps[c][d, s],
                                               pose_gm[c][d, s])
    return pose_aps, iou_aps


def random_rot(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def small_rot(rng, max_deg):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = math.radians(rng.uniform(0, max_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k


@pytest.mark.parametrize("iou_form, axis", [("catre", 1), ("nocs", 0)])
def test_matches_reference_port_on_random_scenes(iou_form, axis):
    rng = np.random.default_rng(11)
    degrees = (0.0, 2.0, 5.0, 10.0, 20.0, 360.0)
    shifts = (0.0, 1.0, 2.0, 5.0, 100.0)
    iou_thres = (0.25, 0.5, 0.75)
    frames, all_p, all_g = [], [], []
    score_pool = rng.permutation(1000)[:400] / 1000.0  # distinct scores
    k = 0
    for f in range(10):
        n_g = rng.integers(1, 5)
        g_cls = rng.integers(0, 6, n_g)
        g_R = np.stack([random_rot(rng) for _ in range(n_g)])
        g_t = rng.normal(size=(n_g, 3)) * 0.05 + np.array([0, 0, 0.8])
        g_size = rng.uniform(0.05, 0.2, size=(n_g, 3))
        g_h = rng.random(n_g) > 0.5
        p_cls, p_R, p_t, p_size, p_sc = [], [], [], [], []
        for j in range(n_g):
            for _ in range(rng.integers(0, 3)):
                p_cls.append(g_cls[j] if rng.random() > 0.1 else rng.integers(0, 6))
                p_R.append(small_rot(rng, 25) @ g_R[j])
                p_t.append(g_t[j] + rng.normal(size=3) * 0.02)
                p_size.append(g_size[j] * rng.uniform(0.8, 1.25, size=3))
                p_sc.append(score_pool[k])
                k += 1
        if not p_cls:
            p_cls, p_R, p_t = [0], [np.eye(3)], [np.array([0, 0, 0.8])]
            p_size, p_sc = [np.full(3, 0.1)], [score_pool[k]]
            k += 1

        def rt(R, t):
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = R, t
            return m

        frames.append({
            "gt_cls": g_cls, "gt_RT": np.stack([rt(R, t) for R, t in zip(g_R, g_t)]),
            "gt_size": g_size, "gt_handle": g_h,
            "pred_cls": np.array(p_cls), "pred_RT": np.stack([rt(R, t) for R, t in zip(p_R, p_t)]),
            "pred_size": np.array(p_size), "pred_score": np.array(p_sc),
        })
        all_g += [(f"f{f}", int(c), R, t, bool(h), s) for c, R, t, h, s in
                  zip(g_cls, g_R, g_t, g_h, g_size)]
        all_p += [(f"f{f}", int(c), float(sc), R, t, s) for c, R, t, s, sc in
                  zip(p_cls, p_R, p_t, p_size, p_sc)]
    ref_pose, ref_iou_ap = reference(frames, degrees, shifts, iou_thres, axis)

    D = torch.float64
    preds = {
        "frame_id": [x[0] for x in all_p],
        "category": torch.tensor([x[1] for x in all_p]),
        "score": torch.tensor([x[2] for x in all_p], dtype=D),
        "R": torch.tensor(np.stack([x[3] for x in all_p]), dtype=D),
        "t": torch.tensor(np.stack([x[4] for x in all_p]), dtype=D),
        "size": torch.tensor(np.stack([x[5] for x in all_p]), dtype=D),
    }
    target = {
        "frame_id": [x[0] for x in all_g],
        "category": torch.tensor([x[1] for x in all_g]),
        "R": torch.tensor(np.stack([x[2] for x in all_g]), dtype=D),
        "t": torch.tensor(np.stack([x[3] for x in all_g]), dtype=D),
        "handle_visible": torch.tensor([x[4] for x in all_g]),
        "size": torch.tensor(np.stack([x[5] for x in all_g]), dtype=D),
    }
    m = NocsMAP(degrees=degrees, shifts=shifts, iou_thresholds=iou_thres, iou_form=iou_form)
    m.update(preds, target)
    res = m.compute()
    np.testing.assert_allclose(res["pose_ap"].numpy(), ref_pose, atol=1e-6)
    np.testing.assert_allclose(res["iou_ap"].numpy(), ref_iou_ap, atol=1e-6)
    # The scenes exercise the interesting range, not just 0 and 1.
    finite = ref_pose[np.isfinite(ref_pose)]
    assert ((finite > 0.05) & (finite < 0.95)).any()
    assert ((ref_iou_ap > 0.05) & (ref_iou_ap < 0.95)).any()


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from rfmpose.metrics.nocs_map import voc_ap  # noqa: E402


@settings(max_examples=200, deadline=None)
@given(st.lists(st.booleans(), min_size=1, max_size=30), st.integers(0, 10), st.randoms())
def test_voc_ap_equals_reference_formula(hits, extra_gt, rnd):
    n = len(hits)
    scores = np.array(rnd.sample(range(1000), n), dtype=np.float64) / 1000.0  # distinct
    num_gt = sum(hits) + extra_gt
    if num_gt == 0:
        return
    pred_match = np.where(np.array(hits), 0, -1)
    expected = ref_ap(pred_match, scores, np.zeros(num_gt))
    got = voc_ap(np.array(hits)[:, None], scores, num_gt)[0]
    assert abs(got - expected) < 1e-6


# -- eval.nocs_results: the files read back the way the NOCS evaluation reads them ----------------
import json  # noqa: E402
import pickle  # noqa: E402

import lightning as L  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from rfmpose import registry  # noqa: E402
from rfmpose.data.readers import read_data_pickle  # noqa: E402
from rfmpose.tasks import eval as eval_task  # noqa: E402

NOCS_KEYS = {"gt_class_ids", "gt_bboxes", "gt_RTs", "gt_scales", "gt_handle_visibility", "pred_class_ids",
             "pred_bboxes", "pred_scores", "pred_RTs", "pred_scales"}


def _scene_samples():
    """Eight frames of 1–4 instances (some of one class twice) with distinct detection scores."""
    rng = np.random.default_rng(5)
    scores = rng.permutation(1000)[:40] / 1000.0
    out, k = [], 0
    for f in range(8):
        for inst in range(1, int(rng.integers(2, 6))):
            y1, x1 = rng.integers(0, 400, 2)
            out.append({
                "points": torch.tensor(rng.normal(size=(16, 3)) * 0.02 + [0, 0, 0.8], dtype=torch.float32),
                "R": torch.tensor(random_rot(rng), dtype=torch.float32),
                "t": torch.tensor(rng.normal(size=3) * 0.1 + [0, 0, 0.8], dtype=torch.float32),
                "size": torch.tensor(rng.uniform(0.05, 0.25, 3), dtype=torch.float32),
                "scale": torch.tensor(0.2), "category": torch.tensor(int(rng.integers(0, 6))),
                "handle_visible": torch.tensor(bool(rng.random() > 0.3)), "frame_id": f"world/test/scene_{f // 4}/{f:04d}",
                "instance_id": torch.tensor(inst), "score": torch.tensor(float(scores[k])),
                "bbox": torch.tensor([y1, x1, y1 + 40, x1 + 60]), "gt_bbox": torch.tensor([y1, x1, y1 + 41, x1 + 59]),
            })
            k += 1
    return out


class _Scenes(L.LightningDataModule):
    def test_dataloader(self):
        return DataLoader(_scene_samples(), batch_size=5, shuffle=False)


class _NoisyTruth:
    """The true pose turned by up to 25°, shifted by ~2 cm, its size off by up to 25 %."""

    name = "noisy truth"

    def estimate_samples(self, batch):
        rng = np.random.default_rng(int(batch["score"].sum() * 1000))
        n = len(batch["R"])
        turn = torch.tensor(np.stack([small_rot(rng, 25) for _ in range(n)]), dtype=torch.float32)
        return {"R": turn @ batch["R"], "t": batch["t"] + torch.tensor(rng.normal(size=(n, 3)) * 0.02, dtype=torch.float32),
                "size": batch["size"] * torch.tensor(rng.uniform(0.8, 1.25, (n, 3)), dtype=torch.float32)}


@pytest.mark.parametrize("iou_form, axis", [("catre", 1), ("nocs", 0)])
def test_nocs_result_files_read_back_as_the_nocs_evaluation_reads_them_give_the_map_of_metrics_json(
        tmp_path, iou_form, axis):
    registry.register("datamodule", "nocs_scenes_test")(_Scenes)
    registry.register("estimator", "noisy_truth_test")(_NoisyTruth)
    try:
        cfg = OmegaConf.create({"task": "eval", "seed": 0, "run_dir": str(tmp_path), "ckpt": "baseline:noisy_truth_test",
                                "data": {"name": "nocs_scenes_test"},
                                "eval": {"nocs_results": True, "iou": iou_form}})
        assert eval_task.run(cfg) == 0
    finally:
        registry.REGISTRY.unregister("datamodule", "nocs_scenes_test")
        registry.REGISTRY.unregister("estimator", "noisy_truth_test")
    m = json.loads((tmp_path / "metrics.json").read_text())
    files = sorted((tmp_path / "nocs_results").glob("results_*.pkl"))
    assert [f.name for f in files][:2] == ["results_scene_0_0000.pkl", "results_scene_0_0001.pkl"] and len(files) == 8
    frames = []
    for f in files:
        res = read_data_pickle(f, "NOCS result")  # numpy arrays only: a restricted unpickler reads it
        assert NOCS_KEYS <= set(res) and res["image_path"].startswith("world/test/scene_")
        assert pickle.loads(f.read_bytes())["gt_RTs"].shape == (len(res["gt_class_ids"]), 4, 4)
        assert res["pred_bboxes"].shape == res["gt_bboxes"].shape == (len(res["pred_class_ids"]), 4)
        frames.append({"gt_cls": res["gt_class_ids"] - 1, "gt_RT": res["gt_RTs"], "gt_size": res["gt_scales"],
                       "gt_handle": res["gt_handle_visibility"].astype(bool), "pred_cls": res["pred_class_ids"] - 1,
                       "pred_RT": res["pred_RTs"], "pred_size": res["pred_scales"], "pred_score": res["pred_scores"]})
    grid = m["map"]["grid"]
    iou_at = [grid["iou_thresholds"].index(x) for x in (0.25, 0.5, 0.75)]
    ref_pose, ref_iou_ap = reference(frames, grid["degrees"], grid["shifts_cm"], (0.25, 0.5, 0.75), axis)
    present = set(np.concatenate([fr["gt_cls"] for fr in frames]).tolist())
    assert len(present) >= 4
    for c, name in enumerate(SYNSET):
        if c not in present:  # no AP (null in metrics.json; the NOCS code averages it as 0)
            assert grid["pose_ap"][name][0][0] is None
            continue
        np.testing.assert_allclose(np.array(grid["pose_ap"][name], float), ref_pose[c], atol=1e-6)
        np.testing.assert_allclose(np.array(grid["iou_ap"][name], float)[iou_at], ref_iou_ap[c], atol=1e-6)
    finite = ref_pose[np.isfinite(ref_pose)]
    assert ((finite > 0.05) & (finite < 0.95)).any()


def test_nocs_results_need_sizes_and_a_later_run_leaves_no_stale_files(tmp_path, tiny_world):
    from rfmpose.cli import main
    from rfmpose.errors import UserError

    run_dir = tmp_path / "run"
    with pytest.raises(UserError, match="eval.nocs_results=true needs predicted and ground-truth sizes"):
        eval_task.run(OmegaConf.create({"task": "eval", "run_dir": str(run_dir), "ckpt": "baseline:centroid",
                                        "data": {"name": "synth", "root": str(tiny_world)},
                                        "eval": {"nocs_results": True}}))
    assert not run_dir.exists()
    args = ["eval", "ckpt=bundled", "data=synth_tiny", f"run_dir={run_dir}", "sampling.num_candidates=4",
            "sampling.steps=2", "eval.nocs_results=true"]
    assert main(args) == 0
    files = sorted((run_dir / "nocs_results").glob("results_*.pkl"))
    recs = [json.loads(x) for x in (run_dir / "predictions.jsonl").read_text().splitlines()]
    assert len(files) == len({r["frame_id"] for r in recs}) > 0
    res = read_data_pickle(files[0], "NOCS result")
    assert NOCS_KEYS <= set(res) and (res["pred_bboxes"][:, 2:] > res["pred_bboxes"][:, :2]).all()
    assert (run_dir / "map_curves.png").is_file()
    (run_dir / "nocs_results" / "results_other_0000.pkl").write_bytes(b"x")
    assert main(args[:-1] + ["eval.max_batches=1"]) == 0  # without nocs_results: none left from the first run
    assert not list((run_dir / "nocs_results").glob("results_*.pkl"))
