"""``rfmpose predict``: every input form, and every bad input exits 2 with no output written."""

from __future__ import annotations

import json

import numpy as np
import pytest
from api_helpers import assert_rotation, cloud

from rfmpose import PoseEstimator
from rfmpose.cli import main

SAMPLING = ["sampling.num_candidates=8", "sampling.steps=4"]


def predict(*args):
    return main(["predict", *map(str, args), *SAMPLING])


def read(path):
    return json.loads(path.read_text())


def test_npz_matches_the_api(tmp_path, fm_ckpt, capsys):
    clouds = np.stack([cloud(300, (0, 0, 0.7), seed=0), cloud(300, (0.4, 0.1, 1.2), seed=1),
                       cloud(300, (-0.3, 0, 2.0), seed=2)])
    cats = np.array(["mug", "bottle", "laptop"])
    np.savez(tmp_path / "objs.npz", points=clouds, category=cats)
    out = tmp_path / "poses.json"
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "objs.npz", "--output", out) == 0
    assert "3 pose(s)" in capsys.readouterr().out
    recs = read(out)
    assert [r["index"] for r in recs] == [0, 1, 2]
    assert [r["category"] for r in recs] == ["mug", "bottle", "laptop"]
    assert all(set(r) == {"index", "category", "R", "t", "inlier_fraction"} for r in recs)
    api = PoseEstimator.from_checkpoint(fm_ckpt, {"num_candidates": 8, "steps": 4}).estimate_batch(list(clouds), list(cats))
    for r, a in zip(recs, api):
        assert_rotation(r["R"])
        assert np.allclose(r["R"], a["R"], atol=1e-6) and np.allclose(r["t"], a["t"], atol=1e-6)


def test_npz_with_category_flag(tmp_path, fm_ckpt):
    np.savez(tmp_path / "o.npz", points=np.stack([cloud(80), cloud(80, seed=1)]))
    out = tmp_path / "p.json"
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "o.npz", "--category", "can", "--output", out) == 0
    assert [r["category"] for r in read(out)] == ["can", "can"]
    # byte-string categories (np.array([b"mug"]), as some writers store them) read as names
    np.savez(tmp_path / "b.npz", points=cloud(80)[None], category=np.array([b"bowl"]))
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "b.npz", "--output", out) == 0
    assert read(out)[0]["category"] == "bowl"


def test_npy_cloud(tmp_path, fm_ckpt):
    pts = cloud(500, (0.2, -0.1, 0.9))
    np.save(tmp_path / "c.npy", pts.astype(np.float64))
    out = tmp_path / "p.json"
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "c.npy", "--category", "camera", "--output", out) == 0
    (rec,) = read(out)
    assert rec["index"] == 0 and rec["category"] == "camera"
    assert_rotation(rec["R"])
    # an untrained model's candidates spread ~0.1 m per axis about the centroid; the estimate
    # averages a mode of them: in the camera frame near the cloud, not at the origin (0.9 m off)
    assert np.linalg.norm(np.asarray(rec["t"]) - pts.mean(0)) < 0.35


def test_ply_cloud(tmp_path, fm_ckpt):
    o3d = pytest.importorskip("open3d")
    pts = cloud(400, (-0.2, 0.1, 1.1))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    assert o3d.io.write_point_cloud(str(tmp_path / "c.ply"), pcd)
    out = tmp_path / "p.json"
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "c.ply", "--category", "bowl", "--output", out) == 0
    (rec,) = read(out)
    api = PoseEstimator.from_checkpoint(fm_ckpt, {"num_candidates": 8, "steps": 4}).estimate(pts, "bowl")
    assert np.allclose(rec["t"], api["t"], atol=1e-5)


def _depth_and_mask(tmp_path):
    """A 64×48 frame: instance 1 on a plane at 0.8 m, instance 2 at 1.5 m, 255 background."""
    from PIL import Image

    depth = np.full((48, 64), 2000, np.uint16)
    mask = np.full((48, 64), 255, np.uint8)
    mask[5:20, 5:25], depth[5:20, 5:25] = 1, 800
    mask[25:45, 30:60], depth[25:45, 30:60] = 2, 1500
    depth[30, 40] = 0  # a hole: not back-projected
    Image.fromarray(depth).save(tmp_path / "depth.png")
    Image.fromarray(mask).save(tmp_path / "mask.png")
    return depth, mask


def _expected_centroid(depth, select, fx, fy, cx, cy):
    v, u = np.nonzero(select & (depth > 0))
    z = depth[v, u] / 1000.0
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], 1).mean(0)


def test_depth_mask_intrinsics(tmp_path, fm_ckpt, capsys):
    depth, mask = _depth_and_mask(tmp_path)
    intr = (60.0, 62.0, 32.0, 24.0)
    out = tmp_path / "p.json"
    base = ["--ckpt", fm_ckpt, "--depth", tmp_path / "depth.png", "--mask", tmp_path / "mask.png",
            "--category", "mug", "--output", out]
    # two instances and no --instance: refused, naming them
    assert predict(*base, "--intrinsics", "60,62,32,24") == 2
    assert "holds instances 1, 2" in capsys.readouterr().err
    assert not out.exists()
    assert predict(*base, "--intrinsics", "60,62,32,24", "--instance", "2") == 0
    (rec,) = read(out)
    centroid = _expected_centroid(depth, mask == 2, *intr)
    assert centroid[2] == pytest.approx(1.5)
    assert np.linalg.norm(np.asarray(rec["t"]) - centroid) < 0.35  # 1.5 m from the origin
    # the same from a JSON intrinsics file, and a binary mask needs no --instance
    (tmp_path / "K.json").write_text(json.dumps({"K": [[60, 0, 32], [0, 62, 24], [0, 0, 1]]}))
    assert predict(*base, "--intrinsics", tmp_path / "K.json", "--instance", "2") == 0
    assert np.allclose(read(out)[0]["t"], rec["t"])
    from PIL import Image

    Image.fromarray(np.where(mask == 1, 255, 0).astype(np.uint8)).save(tmp_path / "binary.png")
    base[5] = tmp_path / "binary.png"
    assert predict(*base, "--intrinsics", "60,62,32,24") == 0
    assert np.linalg.norm(np.asarray(read(out)[0]["t"]) - _expected_centroid(depth, mask == 1, *intr)) < 0.2


def _npz(tmp_path, points, category=("mug",)):
    path = tmp_path / f"in{len(list(tmp_path.glob('in*.npz')))}.npz"
    np.savez(path, points=points, category=np.array(category))
    return path


def _bad_cases(tmp_path, fm_ckpt):
    nan = np.stack([cloud(100), cloud(100, seed=1)])
    nan[1, 3, 0] = np.inf
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"PK\x03\x04 truncated")
    foreign = tmp_path / "foreign.ckpt"
    import torch

    torch.save({"weights": torch.ones(3)}, foreign)
    np.save(tmp_path / "ok.npy", cloud(100))
    np.save(tmp_path / "few.npy", cloud(49))
    (tmp_path / "broken.npz").write_bytes(b"not a zip")
    ck = ["--ckpt", fm_ckpt]
    return {
        "too few points": (ck + ["--input", _npz(tmp_path, cloud(49)[None])], "object 0: 49 points; at least 50"),
        "too few in npy": (ck + ["--input", tmp_path / "few.npy", "--category", "mug"], "49 points"),
        "nan/inf": (ck + ["--input", _npz(tmp_path, nan, ("mug", "can"))], "object 1: 1 of 100 points are NaN or Inf"),
        "wrong shape": (ck + ["--input", _npz(tmp_path, cloud(100)[None, :, :2])], "object 0: shape (100, 2)"),
        "4-d points": (ck + ["--input", _npz(tmp_path, np.zeros((1, 2, 60, 3)))], "expected (M, N, 3)"),
        "unknown category": (ck + ["--input", _npz(tmp_path, cloud(100)[None], ("plane",))], "unknown category 'plane'"),
        "no category": (ck + ["--input", tmp_path / "ok.npy"], "needs --category NAME"),
        "corrupt npz": (ck + ["--input", tmp_path / "broken.npz"], "cannot read the .npz"),
        "missing input": (ck + ["--input", tmp_path / "none.npy", "--category", "mug"], "does not exist"),
        "unreadable ckpt": (["--ckpt", garbage, "--input", tmp_path / "ok.npy", "--category", "mug"], "cannot be read"),
        "foreign ckpt": (["--ckpt", foreign, "--input", tmp_path / "ok.npy", "--category", "mug"], "not an rfmpose checkpoint"),
        "missing ckpt": (["--ckpt", tmp_path / "x.ckpt", "--input", tmp_path / "ok.npy", "--category", "mug"], "does not exist"),
        "bad intrinsics": (ck + ["--depth", tmp_path / "depth.png", "--mask", tmp_path / "mask.png", "--instance", "1",
                                 "--intrinsics", "60,62,32", "--category", "mug"], "expected 4 values"),
        "unknown instance": (ck + ["--depth", tmp_path / "depth.png", "--mask", tmp_path / "mask.png", "--instance", "7",
                                   "--intrinsics", "60,62,32,24", "--category", "mug"], "--instance 7 does not occur"),
    }


CASES = ["too few points", "too few in npy", "nan/inf", "wrong shape", "4-d points", "unknown category",
         "no category", "corrupt npz", "missing input", "unreadable ckpt", "foreign ckpt", "missing ckpt",
         "bad intrinsics", "unknown instance"]


@pytest.mark.parametrize("previous", [False, True], ids=["no-output", "previous-output"])
def test_bad_inputs_exit_2_and_write_nothing(tmp_path, fm_ckpt, capsys, previous):
    _depth_and_mask(tmp_path)
    cases = _bad_cases(tmp_path, fm_ckpt)
    assert sorted(cases) == sorted(CASES)
    for name in CASES:
        args, message = cases[name]
        out = tmp_path / "out" / "poses.json"
        if previous:
            out.parent.mkdir(exist_ok=True)
            out.write_text("previous run\n")
        code = predict(*args, "--output", out)
        err = capsys.readouterr().err
        assert code == 2, name
        assert message in err, (name, err)
        assert err.startswith("rfmpose predict: error: ") and err.count("\n") == 1, (name, err)
        if previous:
            assert out.read_text() == "previous run\n", name
            assert sorted(p.name for p in out.parent.iterdir()) == ["poses.json"], name  # no temp file left
        else:
            assert not out.exists(), name


def test_bundled_model_missing_from_the_cli(tmp_path, monkeypatch, capsys):
    import rfmpose.api as api

    monkeypatch.setattr(api, "DEFAULT_MODEL", tmp_path / "default_model.ckpt")
    np.save(tmp_path / "c.npy", cloud(100))
    out = tmp_path / "p.json"
    assert predict("--input", tmp_path / "c.npy", "--category", "mug", "--output", out) == 2
    err = capsys.readouterr().err
    assert "bundled default model is missing" in err and "--ckpt PATH" in err
    assert not out.exists()


def test_missing_output_and_input_flags(tmp_path, fm_ckpt, capsys):
    np.save(tmp_path / "c.npy", cloud(100))
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "c.npy", "--category", "mug") == 2
    assert "no --output" in capsys.readouterr().err
    assert predict("--ckpt", fm_ckpt, "--output", tmp_path / "p.json") == 2
    assert "no input" in capsys.readouterr().err
    assert not (tmp_path / "p.json").exists()


def _hostile_files(tmp_path):
    """Depth images, masks and point files that must each be refused with a one-line error."""
    from PIL import Image

    depth, mask = _depth_and_mask(tmp_path)
    rng = np.random.default_rng(0)
    Image.fromarray(depth[:40]).save(tmp_path / "short_depth.png")
    Image.fromarray(rng.integers(0, 255, (48, 64, 3)).astype(np.uint8)).save(tmp_path / "photo.png")
    Image.fromarray(rng.integers(0, 255, (48, 64, 4)).astype(np.uint8)).save(tmp_path / "rgba.png")
    Image.fromarray((depth // 10).astype(np.uint8)).save(tmp_path / "depth8.png")
    Image.fromarray(depth.astype(np.float32) / 1000).save(tmp_path / "depth_m.tiff")
    np.save(tmp_path / "dm.npy", depth.astype(np.float32) / 1000)
    Image.fromarray(np.zeros_like(depth)).save(tmp_path / "zero_depth.png")
    Image.fromarray(np.full_like(mask, 255)).save(tmp_path / "background.png")
    Image.fromarray(np.zeros_like(mask)).save(tmp_path / "zeros.png")
    Image.fromarray(np.where(mask == 1, 300, 0).astype(np.uint16)).save(tmp_path / "mask16.png")
    np.savez(tmp_path / "none.npz", points=np.zeros((0, 100, 3)), category=np.array([], dtype="<U3"))
    ply = tmp_path / "full.ply"
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\nproperty float y\n" \
             "property float z\nend_header\n"
    ply.write_bytes(header.encode() + cloud(100).astype("<f4").tobytes())
    (tmp_path / "cut.ply").write_bytes(ply.read_bytes()[:-600])
    (tmp_path / "xy.ply").write_text("ply\nformat ascii 1.0\nelement vertex 60\nproperty float x\nproperty float y\n"
                                     "end_header\n" + "0.1 0.2\n" * 60)


def _depth_case(depth="depth.png", mask="mask.png", *extra):
    return ["--depth", depth, "--mask", mask, "--intrinsics", "60,62,32,24", *extra]


HOSTILE = {
    "depth size": (_depth_case("short_depth.png", "mask.png", "--instance", "1", "--category", "mug"),
                   "short_depth.png is 64x40 but --mask"),
    "colour photo as depth": (_depth_case("photo.png", "mask.png", "--instance", "1", "--category", "mug"),
                              "photo.png is a colour image"),
    "4-channel depth": (_depth_case("rgba.png", "mask.png", "--instance", "1", "--category", "mug"),
                        "rgba.png has 4 channels"),
    "8-bit depth": (_depth_case("depth8.png", "mask.png", "--instance", "1", "--category", "mug"),
                    "depth8.png is 8-bit (at most 255 mm)"),
    "float depth": (_depth_case("depth_m.tiff", "mask.png", "--instance", "1", "--category", "mug"),
                    "depth_m.tiff has dtype float32 and shape (48, 64); expected a single-channel 16-bit PNG in "
                    "millimetres (or CAMERA25's 3-channel encoding): a float depth is usually metres; convert it with "
                    "PIL.Image.fromarray(np.round(depth_m * 1000).astype(np.uint16)).save('depth.png')"),
    "npy depth": (_depth_case("dm.npy", "mask.png", "--instance", "1", "--category", "mug"),
                  "dm.npy is a NumPy array file, not an image; depth must be a single-channel 16-bit PNG in "
                  "millimetres: convert it with d = np.load("),
    "all-zero depth": (_depth_case("zero_depth.png", "mask.png", "--instance", "1", "--category", "mug"),
                       "the selected pixels have no valid depth (> 0)"),
    "mask without instance": (_depth_case("depth.png", "background.png", "--category", "mug"),
                              "background.png holds no instance: every pixel is 255"),
    "all-zero mask": (_depth_case("depth.png", "zeros.png", "--category", "mug"), "zeros.png selects no pixels"),
    "background as instance": (_depth_case("depth.png", "mask.png", "--instance", "255", "--category", "mug"),
                               "--instance 255 is the background"),
    "16-bit mask": (_depth_case("depth.png", "mask16.png", "--category", "mug"), "mask16.png holds values up to 300"),
    "unknown category (depth)": (_depth_case("depth.png", "mask.png", "--instance", "1", "--category", "plane"),
                                 "unknown category 'plane'"),
    "npz without clouds": (["--input", "none.npz"], "points has shape (0, 100, 3): no clouds"),
    "truncated ply": (["--input", "cut.ply", "--category", "mug"], "cut.ply: the .ply is truncated or corrupt"),
    "ply without z": (["--input", "xy.ply", "--category", "mug"], "vertices have properties x, y; expected x, y, z"),
}


def test_hostile_depth_mask_and_files_exit_2_and_keep_the_previous_output(tmp_path, fm_ckpt, capsys):
    _hostile_files(tmp_path)
    out = tmp_path / "out" / "poses.json"
    out.parent.mkdir()
    for name, (args, message) in HOSTILE.items():
        out.write_text("previous run\n")
        args = [tmp_path / a if str(a).endswith((".png", ".tiff", ".npz", ".npy", ".ply")) else a for a in args]
        code = predict("--ckpt", fm_ckpt, *args, "--output", out)
        err = capsys.readouterr().err
        assert code == 2, name
        assert message in err, (name, err)
        assert err.startswith("rfmpose predict: error: ") and err.count("\n") == 1, (name, err)
        assert out.read_text() == "previous run\n", name
        assert [p.name for p in out.parent.iterdir()] == ["poses.json"], name


def test_two_million_point_npy_is_resampled(tmp_path, fm_ckpt):
    np.save(tmp_path / "big.npy", cloud(2_000_000, (0.0, 0.1, 1.3)))
    out = tmp_path / "p.json"
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "big.npy", "--category", "bowl", "--output", out) == 0
    (rec,) = read(out)
    assert_rotation(rec["R"])
    assert np.linalg.norm(np.asarray(rec["t"]) - np.array([0.0, 0.1, 1.3])) < 0.2


def test_an_output_that_is_an_input_is_refused_and_the_input_kept(tmp_path, fm_ckpt, capsys, monkeypatch):
    import os
    import shutil

    _depth_and_mask(tmp_path)
    np.save(tmp_path / "c.npy", cloud(100))
    ckpt = tmp_path / "model.ckpt"
    shutil.copy(fm_ckpt, ckpt)
    (tmp_path / "link.json").symlink_to(tmp_path / "c.npy")
    os.link(tmp_path / "c.npy", tmp_path / "hard.json")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    monkeypatch.chdir(tmp_path)
    npy = ["--ckpt", ckpt, "--input", "c.npy", "--category", "mug"]
    depth = ["--ckpt", ckpt, "--depth", tmp_path / "depth.png", "--mask", "mask.png", "--instance", "1",
             "--intrinsics", "60,62,32,24", "--category", "mug"]
    cases = [(npy, "c.npy", "--input c.npy"), (npy, "./c.npy", "--input c.npy"),
             (npy, tmp_path / "c.npy", "--input c.npy"), (npy, "link.json", "--input c.npy"),
             (npy, "hard.json", "--input c.npy"), (npy, ckpt, f"--ckpt {ckpt}"),
             (depth, "./depth.png", f"--depth {tmp_path / 'depth.png'}"), (depth, tmp_path / "mask.png", "--mask mask.png")]
    for args, out, named in cases:
        code = predict(*args, "--output", out)
        err = capsys.readouterr().err
        assert code == 2, (out, err)
        assert f"--output {os.path.normpath(out)} is the same file as {named}; choose another" in err, err
        assert err.startswith("rfmpose predict: error: ") and err.count("\n") == 1, err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_a_read_only_output_is_refused_before_any_work(tmp_path, fm_ckpt, capsys):
    import os

    np.save(tmp_path / "c.npy", cloud(100))
    out = tmp_path / "p.json"
    out.write_text("previous run\n")
    os.chmod(out, 0o444)
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "c.npy", "--category", "mug", "--output", out) == 2
    err = capsys.readouterr().err
    assert err == f"rfmpose predict: error: --output {out} is read-only; not replacing it (make it writable or write elsewhere)\n"
    assert out.read_text() == "previous run\n" and sorted(p.name for p in tmp_path.iterdir()) == ["c.npy", "p.json"]


def test_depth_in_the_wrong_unit_is_refused(tmp_path, fm_ckpt, capsys):
    from PIL import Image

    depth = np.full((48, 64), 0, np.uint16)
    mask = np.full((48, 64), 0, np.uint8)
    mask[5:40, 5:50], depth[5:40, 5:50] = 1, 14800  # 14.8 m: a depth PNG in tenths of millimetres
    Image.fromarray(depth).save(tmp_path / "d.png")
    Image.fromarray(mask).save(tmp_path / "m.png")
    out = tmp_path / "p.json"
    assert predict("--ckpt", fm_ckpt, "--depth", tmp_path / "d.png", "--mask", tmp_path / "m.png",
                   "--intrinsics", "60,62,32,24", "--category", "mug", "--output", out) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the masked pixels are 14.8 m away (median)" in err and "millimetres" in err
    assert not out.exists()


def test_candidates_output_is_checked_with_the_json_before_anything_is_written(tmp_path, fm_ckpt, capsys):
    """An input named like the candidates file, or a read-only candidates file: refused, and the
    previous JSON and candidates stay as they were."""
    import os

    np.save(tmp_path / "c.npy", cloud(300, (0.1, 0.0, 0.8)))
    out = tmp_path / "p.json"
    out.write_text("previous\n")
    clash = tmp_path / "p.candidates.npz"
    np.save(tmp_path / "in.npy", cloud(300, (0.1, 0.0, 0.8)))
    os.replace(tmp_path / "in.npy", clash)  # an input that happens to have the candidates file's name
    assert predict("--ckpt", fm_ckpt, "--input", clash, "--category", "mug", "--output", out, "--candidates") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--candidates" in err and "same file as --input" in err
    assert out.read_text() == "previous\n"
    os.chmod(clash, 0o444)
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "c.npy", "--category", "mug", "--output", out,
                   "--candidates") == 2
    err = capsys.readouterr().err.strip()
    assert "read-only" in err and out.read_text() == "previous\n"
    os.chmod(clash, 0o644)
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "c.npy", "--category", "mug", "--output", out,
                   "--candidates") == 0
    assert read(out)[0]["category"] == "mug" and np.load(clash)["R"].shape[0] == 1


@pytest.mark.parametrize("failing", ["candidates", "json"])
def test_a_failed_write_replaces_neither_the_json_nor_the_candidates(tmp_path, fm_ckpt, capsys, monkeypatch, failing):
    """The JSON and its candidates file are one transaction: a write that fails (a full disk) on
    either leaves both as they were, and the message names the file that failed."""
    import errno
    import os

    np.save(tmp_path / "c.npy", cloud(300, (0.1, 0.0, 0.8)))
    out, cands = tmp_path / "p.json", tmp_path / "p.candidates.npz"
    out.write_text("previous\n")
    cands.write_bytes(b"previous candidates")
    real_fsync, calls = os.fsync, []

    def full_disk(fd):  # the candidates are synced first, then the JSON
        calls.append(fd)
        if len(calls) == {"candidates": 1, "json": 2}[failing]:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full_disk)
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "c.npy", "--category", "mug", "--output", out,
                   "--candidates") == 2
    err = capsys.readouterr().err.strip()
    named = {"candidates": f"--candidates {cands}", "json": f"--output {out}"}[failing]
    assert err == f"rfmpose predict: error: {named}: cannot write it (No space left on device); neither file was replaced"
    assert out.read_text() == "previous\n" and cands.read_bytes() == b"previous candidates"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npy", "p.candidates.npz", "p.json"]  # no staging left


def test_bop_csv_has_the_bop19_columns_rotations_and_millimetres(tmp_path, fm_ckpt, capsys):
    clouds = np.stack([cloud(300, (0, 0, 0.7), seed=0), cloud(300, (0.4, 0.1, 1.2), seed=1)])
    np.savez(tmp_path / "objs.npz", points=clouds, category=np.array(["mug", "bowl"]))
    as_json, as_bop = tmp_path / "poses.json", tmp_path / "poses.csv"
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "objs.npz", "--output", as_json) == 0
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "objs.npz", "--output", as_bop, "--format", "bop",
                   "--bop-scene", 48, "--bop-image", 7, "--bop-obj-ids", "mug=12") == 0
    capsys.readouterr()
    lines = as_bop.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time" and len(lines) == 3
    for line, rec in zip(lines[1:], read(as_json)):
        scene, image, obj, score, R, t, seconds = line.split(",")
        assert (scene, image, score) == ("48", "7", "1") and float(seconds) > 0
        assert obj == {"mug": "12", "bowl": "2"}[rec["category"]]  # mapped, else the NOCS class id
        assert np.allclose(np.array(R.split(), float).reshape(3, 3), rec["R"], atol=1e-5)
        assert np.allclose(np.array(t.split(), float), 1000 * np.asarray(rec["t"]), atol=1e-2)  # mm


def test_the_bop_score_is_the_confidence_of_a_calibrated_model(tmp_path):
    clouds = np.stack([cloud(300, (0, 0, 0.7), seed=0), cloud(300, (0.4, 0.1, 1.2), seed=1)])
    np.savez(tmp_path / "objs.npz", points=clouds, category=np.array(["mug", "bowl"]))
    as_json, as_bop = tmp_path / "poses.json", tmp_path / "poses.csv"
    fast = ("sampling.num_candidates=8", "sampling.steps=5")
    assert predict("--input", tmp_path / "objs.npz", "--output", as_json, *fast) == 0  # the bundled model
    assert predict("--input", tmp_path / "objs.npz", "--output", as_bop, "--format", "bop", *fast) == 0
    scores = [float(line.split(",")[3]) for line in as_bop.read_text().splitlines()[1:]]
    assert scores == pytest.approx([rec["confidence"] for rec in read(as_json)], abs=1e-4)


@pytest.mark.parametrize(("args", "message"), [
    (["--output", "p.json", "--format", "bop"], "expected a path ending in .csv"),
    (["--output", "p.csv"], "or --format bop for a .csv"),
    (["--output", "p.csv", "--format", "bop", "--bop-obj-ids", "cup=3"], "'cup=3' is not category=id"),
    (["--output", "p.csv", "--format", "bop", "--candidates"], "--candidates goes with the JSON output"),
])
def test_bop_output_refusals(tmp_path, fm_ckpt, capsys, args, message):
    np.save(tmp_path / "c.npy", cloud(300, (0.1, 0.0, 0.8)))
    args = [a if not a.startswith("p.") else str(tmp_path / a) for a in args]
    assert predict("--ckpt", fm_ckpt, "--input", tmp_path / "c.npy", "--category", "mug", *args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not list(tmp_path.glob("p.*"))
