"""In-process ``rfmpose eval`` on a tiny fake datamodule with the centroid baseline."""

import json
import math

import lightning as L
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from torch.utils.data import DataLoader

from rfmpose import registry
from rfmpose.errors import UserError
from rfmpose.geometry.rotations import rotation_about_y
from rfmpose.tasks import eval as eval_task

BOTTLE, BOWL, CAMERA, CAN, LAPTOP, MUG = range(6)


def make_samples():
    """Six instances over three frames. The centroid baseline predicts the identity rotation
    and the points' mean; the points are placed so that each error is known by hand."""
    out = []

    def add(frame, inst, cat, rot, t, offset, handle=True):
        # Points whose mean is t + offset: the translation error is |offset| × 100 cm.
        base = torch.tensor([[0.01, 0, 0], [-0.01, 0, 0], [0, 0.01, 0], [0, -0.01, 0]],
                            dtype=torch.float32)
        pts = base + torch.tensor(t, dtype=torch.float32) + torch.tensor(offset)
        out.append({
            "points": pts.float(),
            "R": rot.float(),
            "t": torch.tensor(t, dtype=torch.float32),
            "size": torch.tensor([0.1, 0.1, 0.1]),
            "scale": torch.tensor(0.17),
            "category": torch.tensor(cat),
            "handle_visible": torch.tensor(handle),
            "frame_id": frame,
            "instance_id": torch.tensor(inst),
            "score": torch.tensor(1.0),
        })

    ry = lambda deg: rotation_about_y(torch.tensor(math.radians(deg)))  # noqa: E731
    add("synth/test/00000", 1, BOTTLE, ry(40), [0.0, 0.0, 0.5], [0.01, 0.0, 0.0])  # 0°, 1 cm
    add("synth/test/00000", 2, CAMERA, ry(8), [0.1, 0.0, 0.6], [0.0, 0.0, 0.0])  # 8°, 0 cm
    add("synth/test/00001", 1, MUG, ry(30), [0.0, 0.1, 0.5], [0.0, 0.03, 0.0], False)  # 0°, 3
    add("synth/test/00001", 2, MUG, ry(30), [0.2, 0.1, 0.5], [0.0, 0.0, 0.0], True)  # 30°, 0
    add("synth/test/00002", 1, LAPTOP, ry(3), [0.0, 0.0, 0.7], [0.0, 0.0, 0.015])  # 3°, 1.5
    add("synth/test/00002", 2, BOWL, ry(90), [0.1, 0.1, 0.7], [0.08, 0.0, 0.0])  # 0°, 8 cm
    return out


class FakeDataModule(L.LightningDataModule):
    def __init__(self, batch_size: int = 4):
        super().__init__()
        self.batch_size = batch_size
        self.stages = []

    def setup(self, stage=None):
        self.stages.append(stage)

    def test_dataloader(self):
        return DataLoader(make_samples(), batch_size=self.batch_size, shuffle=False)


@pytest.fixture
def fake_datamodule(monkeypatch):
    registry.register("datamodule", "fake_eval_test")(FakeDataModule)
    yield "fake_eval_test"
    registry.REGISTRY.unregister("datamodule", "fake_eval_test")


def make_cfg(tmp_path, **over):
    cfg = {
        "task": "eval", "seed": 0, "run_dir": str(tmp_path), "ckpt": "baseline:centroid",
        "data": {"name": "fake_eval_test", "batch_size": 4},
        "sampling": {"num_candidates": 5, "steps": 2, "keep_ratio": 0.6},
    }
    cfg.update(over)
    return OmegaConf.create(cfg)


def test_eval_writes_both_files_and_prints_the_table(tmp_path, fake_datamodule, capsys):
    assert eval_task.run(make_cfg(tmp_path)) == 0
    printed = capsys.readouterr().out
    metrics_path, preds_path = tmp_path / "metrics.json", tmp_path / "predictions.jsonl"
    assert f"metrics: {metrics_path}" in printed and f"predictions: {preds_path}" in printed
    assert "| baseline: centroid" in printed and "5°2cm" in printed
    assert not list(tmp_path.glob(".*.tmp"))  # no temp files left behind

    lines = preds_path.read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    assert len(recs) == 6
    by_key = {(r["frame_id"], r["instance_id"]): r for r in recs}
    # Hand-computed errors: (rotation °, translation cm).
    expected = {
        ("synth/test/00000", 1): ("bottle", 0.0, 1.0),
        ("synth/test/00000", 2): ("camera", 8.0, 0.0),
        ("synth/test/00001", 1): ("mug", 0.0, 3.0),
        ("synth/test/00001", 2): ("mug", 30.0, 0.0),
        ("synth/test/00002", 1): ("laptop", 3.0, 1.5),
        ("synth/test/00002", 2): ("bowl", 0.0, 8.0),
    }
    for key, (cat, rot, trans) in expected.items():
        r = by_key[key]
        assert r["category"] == cat
        assert abs(r["rot_err_deg"] - rot) < 1e-4, key
        assert abs(r["trans_err_cm"] - trans) < 1e-4, key
        assert np.allclose(r["R_pred"], np.eye(3)) and len(r["t_gt"]) == 3
        assert "size_gt" in r and "size_pred" not in r
    assert by_key[("synth/test/00001", 1)]["handle_visible"] is False

    m = json.loads(metrics_path.read_text())
    assert m["method"] == "baseline: centroid" and m["num_instances"] == 6
    assert m["config"]["ckpt"] == "baseline:centroid" and m["config"]["data"]["batch_size"] == 4
    per = m["accuracy"]["per_category"]
    # bottle 0°1cm → all four; camera 8°0cm → 10° only; mug: one of two at every threshold;
    # laptop 3°1.5cm → all four; bowl 8 cm → none; can absent → null.
    assert per["bottle"]["5deg2cm"] == 1.0 and per["camera"]["5deg5cm"] == 0.0
    assert per["camera"]["10deg2cm"] == 1.0
    assert per["mug"]["5deg2cm"] == 0.0 and per["mug"]["5deg5cm"] == 0.5
    assert per["mug"]["10deg5cm"] == 0.5 and per["bowl"]["10deg5cm"] == 0.0
    assert per["can"]["5deg2cm"] is None and per["can"]["count"] == 0
    mean = m["accuracy"]["mean"]
    assert abs(mean["5deg2cm"] - (1 + 0 + 0 + 1 + 0) / 5) < 1e-6
    assert abs(mean["5deg5cm"] - (1 + 0 + 0.5 + 1 + 0) / 5) < 1e-6
    assert abs(mean["10deg2cm"] - (1 + 1 + 0 + 1 + 0) / 5) < 1e-6
    assert abs(mean["10deg5cm"] - (1 + 1 + 0.5 + 1 + 0) / 5) < 1e-6
    assert abs(per["mug"]["rot_err"] - 15.0) < 1e-4 and abs(per["mug"]["trans_err"] - 1.5) < 1e-4
    # mAP with ground-truth masks and no predicted size: the camera, laptop and bottle are
    # found at 10°5cm, the mugs once out of two, the bowl never.
    mp = m["map"]
    assert mp["iou_matching"] is False and "IoU25" not in mp["mean"]
    assert abs(mp["per_category"]["mug"]["10deg5cm"] - 0.5) < 1e-6
    assert abs(mp["mean"]["10deg5cm"] - (1 + 1 + 0.5 + 1 + 0) / 5) < 1e-6
    assert len(mp["grid"]["degrees"]) == 47 and len(mp["grid"]["shifts_cm"]) == 22
    print(printed)  # shown with pytest -s: the example table of the report


def test_eval_needs_a_checkpoint(tmp_path, fake_datamodule):
    with pytest.raises(UserError, match="ckpt="):
        eval_task.run(make_cfg(tmp_path, ckpt=None))
    with pytest.raises(UserError, match="does not exist"):
        eval_task.run(make_cfg(tmp_path, ckpt=str(tmp_path / "nope.ckpt")))
    assert not (tmp_path / "metrics.json").exists()


def test_eval_settings_and_bad_split(tmp_path, fake_datamodule, capsys):
    cfg = make_cfg(tmp_path, eval={"max_batches": 1, "map": False})
    assert eval_task.run(cfg) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["num_instances"] == 4 and "map" not in m
    assert len((tmp_path / "predictions.jsonl").read_text().splitlines()) == 4
    with pytest.raises(UserError, match="eval.split"):
        eval_task.run(make_cfg(tmp_path, eval={"split": "train"}))
    with pytest.raises(UserError, match="data"):
        eval_task.run(make_cfg(tmp_path, data={"name": "no_such_datamodule"}))


def test_cli_eval_on_the_tiny_synthetic_world(tiny_world, tmp_path, capsys):
    """``rfmpose eval ckpt=baseline:centroid data=synth_tiny`` end to end."""
    from rfmpose.cli import main

    run_dir = tmp_path / "run"
    assert main(["eval", "ckpt=baseline:centroid", "data=synth_tiny", f"run_dir={run_dir}"]) == 0
    out = capsys.readouterr().out
    assert "| baseline: centroid" in out and str(run_dir / "metrics.json") in out
    m = json.loads((run_dir / "metrics.json").read_text())
    recs = [json.loads(x) for x in (run_dir / "predictions.jsonl").read_text().splitlines()]
    assert m["num_instances"] == len(recs) > 0
    assert sum(v["count"] for v in m["accuracy"]["per_category"].values()) == len(recs)
    assert m["config"]["data"]["name"] == "synth" and m["config"]["task"] == "eval"
    assert all(r["frame_id"].startswith("synth/test/") for r in recs)


class GroundTruthPoseStretchedBox:
    """Ground-truth pose, size stretched 2.5× along y: the predicted box contains the true one,
    so every IoU is 1 / 2.5 = 0.4 (y is the symmetry axis, so the symmetric IoU is 0.4 too)."""

    name = "gt pose, stretched box"

    def estimate_samples(self, batch):
        return {"R": batch["R"], "t": batch["t"],
                "size": batch["size"] * torch.tensor([1.0, 2.5, 1.0])}


def test_hand_computed_iou_through_the_eval_path(tmp_path, fake_datamodule, capsys):
    registry.register("estimator", "gt_stretched_test")(GroundTruthPoseStretchedBox)
    try:
        assert eval_task.run(make_cfg(tmp_path, ckpt="baseline:gt_stretched_test")) == 0
    finally:
        registry.REGISTRY.unregister("estimator", "gt_stretched_test")
    printed = capsys.readouterr().out
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["map"]["iou_matching"] is True
    assert m["map"]["mean"]["IoU25"] == pytest.approx(1.0)
    assert m["map"]["mean"]["IoU50"] == pytest.approx(0.0)
    assert m["map"]["mean"]["IoU75"] == pytest.approx(0.0)
    # Relative size error: |2.5 − 1| on one side of three, every instance.
    assert m["size"]["mean_rel_err"] == pytest.approx(0.5)
    assert set(m["size"]["per_category_rel_err"]) == {"bottle", "bowl", "camera", "mug", "laptop"}
    assert "IoU25" in printed and "Mean relative size error (%): 50.0" in printed
    recs = [json.loads(x) for x in (tmp_path / "predictions.jsonl").read_text().splitlines()]
    assert all(r["size_pred"][1] == pytest.approx(2.5 * r["size_gt"][1]) for r in recs)
    # The IoU curve of map_curves.png: AP 1 up to the true IoU (1/2.5 = 0.4), 0 above it.
    grid = m["map"]["grid"]
    curve = dict(zip(grid["iou_thresholds"], grid["mean_iou_ap"]))
    assert len(curve) == 101 and curve[0.39] == pytest.approx(1.0) and curve[0.41] == pytest.approx(0.0)
    assert [k for k in m["map"]["mean"] if k.startswith("IoU")] == ["IoU25", "IoU50", "IoU75"]
    assert (tmp_path / "map_curves.png").read_bytes()[:4] == b"\x89PNG"


class FakeWithTrainSizes(FakeDataModule):
    """The fake split plus a training split whose mean sizes are known: 0.2 m cubes for the
    categories of the test split, except bottles (0.05 × 0.2 × 0.05)."""

    def setup(self, stage=None):
        super().setup(stage)
        cats = np.array([BOTTLE, BOTTLE, BOWL, CAMERA, MUG, LAPTOP])
        size = np.full((6, 3), 0.2, np.float32)
        size[0], size[1] = [0.04, 0.1, 0.04], [0.06, 0.3, 0.06]
        crops = type("Crops", (), {"fields": {"size": size, "category": cats}})()
        self.train_set = type("Set", (), {"crops": crops})()


def test_train_mean_size_baseline(tmp_path, capsys):
    registry.register("datamodule", "fake_sized_test")(FakeWithTrainSizes)
    try:
        cfg = make_cfg(tmp_path, data={"name": "fake_sized_test", "batch_size": 4},
                       eval={"size": "train_mean"})
        assert eval_task.run(cfg) == 0
    finally:
        registry.REGISTRY.unregister("datamodule", "fake_sized_test")
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["method"] == "baseline: centroid + train-mean size"
    recs = [json.loads(x) for x in (tmp_path / "predictions.jsonl").read_text().splitlines()]
    sizes = {r["category"]: r["size_pred"] for r in recs}
    assert sizes["bottle"] == pytest.approx([0.05, 0.2, 0.05])
    assert sizes["bowl"] == pytest.approx([0.2, 0.2, 0.2])
    # ground truth is 0.1 m cubes: bottle (0.5 + 1 + 0.5) / 3, every other category 1.0
    assert m["size"]["per_category_rel_err"]["bottle"] == pytest.approx(2 / 3)
    assert m["size"]["per_category_rel_err"]["bowl"] == pytest.approx(1.0)
    assert "IoU50" in m["map"]["mean"]


def test_train_mean_size_needs_every_category_in_training(tiny_world, tmp_path, capsys):
    from rfmpose.cli import main

    # The tiny world's training split lacks a category of its test split.
    code = main(["eval", "ckpt=baseline:centroid", "data=synth_tiny", "eval.size=train_mean",
                 f"run_dir={tmp_path / 'run'}"])
    err = capsys.readouterr().err
    assert code == 2 and "eval.size=train_mean: no training instances of" in err
    assert not (tmp_path / "run" / "metrics.json").exists()


def test_unknown_size_source_is_a_user_error(tmp_path, fake_datamodule):
    with pytest.raises(UserError, match="eval.size='guess'"):
        eval_task.run(make_cfg(tmp_path, eval={"size": "guess"}))


def test_a_failed_write_leaves_the_earlier_run_folder_as_it_was(tiny_world, tmp_path, capsys, monkeypatch):
    """The results of an eval are one transaction: a write that fails part way (a full disk)
    replaces none of the earlier run's files; a second eval into the folder replaces them all."""
    import errno
    import os

    from rfmpose.cli import main

    run_dir = tmp_path / "run"
    args = ["eval", "ckpt=baseline:centroid", "data=synth_tiny", f"run_dir={run_dir}"]
    assert main(args) == 0
    before = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    assert set(before) == {"config.yaml", "map_curves.png", "metrics.json", "predictions.jsonl"}
    real_fsync, calls = os.fsync, []

    def full_disk(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full_disk)
    assert main([*args, "seed=5"]) == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and "left as it was" in err
    assert {p.name: p.read_bytes() for p in run_dir.iterdir()} == before  # nothing replaced, no temp files
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert main([*args, "seed=5"]) == 0
    assert "replacing the results of an earlier eval" in capsys.readouterr().err
    assert "seed: 5" in (run_dir / "config.yaml").read_text()


@pytest.mark.parametrize("holds", ["track", "yours"])
def test_eval_into_a_folder_of_another_run_or_of_your_files_is_refused(holds, tiny_world, tmp_path, capsys):
    """A run folder is new, empty or an earlier eval's: an eval into a track run's folder, or one
    holding a config.yaml of yours without metrics.json, would mix runs: refused, nothing changed."""
    from rfmpose.cli import main

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    files = {"track": {"track.jsonl": "{}\n", "summary.json": "{}\n", "config.yaml": "task: track\n"},
             "yours": {"config.yaml": "my: settings\n", "notes.txt": "mine\n"}}[holds]
    for name, text in files.items():
        (run_dir / name).write_text(text)
    assert main(["eval", "ckpt=baseline:centroid", "data=synth_tiny", f"run_dir={run_dir}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert {"track": f"run_dir={run_dir} holds the results of an earlier track run (summary.json, track.jsonl); eval "
                     "writes into a new or empty folder or an earlier eval run's (replacing its results); choose "
                     "another run_dir",
            "yours": f"run_dir={run_dir} is not empty and not an earlier eval run (no metrics.json; it holds "
                     "config.yaml, notes.txt)"}[holds] in err
    assert {p.name: p.read_text() for p in run_dir.iterdir()} == files


def test_a_later_eval_without_candidates_or_figures_removes_the_earlier_ones(tiny_world, tmp_path, capsys):
    """candidates.npz (and map_curves.png) of an earlier eval are not left beside the new
    predictions they do not belong to: removed once the new results are in place."""
    from rfmpose.cli import main

    run_dir = tmp_path / "run"
    args = ["eval", "ckpt=bundled", "data=synth_tiny", f"run_dir={run_dir}", "sampling.num_candidates=4",
            "sampling.steps=2", "eval.max_batches=1"]
    assert main([*args, "eval.save_candidates=true"]) == 0
    assert {"candidates.npz", "map_curves.png"} <= {p.name for p in run_dir.iterdir()}
    assert main([*args, "eval.map=false"]) == 0
    capsys.readouterr()
    # (the bundled model is calibrated: each run writes its confidence.png)
    assert sorted(p.name for p in run_dir.iterdir()) == ["confidence.png", "config.yaml", "metrics.json",
                                                         "predictions.jsonl"]


@pytest.mark.parametrize("refusal", ["empty_checkpoint", "missing_data_root"])
def test_a_refused_eval_leaves_no_new_run_folder(refusal, tiny_world, tmp_path, capsys):
    from rfmpose.cli import main

    (tmp_path / "empty.ckpt").write_bytes(b"")
    run_dir = tmp_path / "new" / "run"
    extra = {"empty_checkpoint": [f"ckpt={tmp_path / 'empty.ckpt'}", "data=synth_tiny"],
             "missing_data_root": ["ckpt=baseline:centroid", f"data.root={tmp_path / 'nowhere'}"]}[refusal]
    assert main(["eval", *extra, f"run_dir={run_dir}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and {"empty_checkpoint": "is empty (0 bytes)",
                                           "missing_data_root": "no synthetic world at"}[refusal] in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.ckpt"]  # neither run nor new/ is left
