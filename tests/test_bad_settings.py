"""Settings and files that used to be taken silently or to crash: one-line errors, nothing written."""

from __future__ import annotations

import re

import numpy as np
import pytest

from rfmpose.cli import main


@pytest.fixture
def objects(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    np.savez("objs.npz", points=rng.normal(0, 0.03, (1, 200, 3)) + [0, 0, 0.8], category=np.array(["mug"]))
    return tmp_path


@pytest.mark.parametrize(("args", "message"), [
    (["sampling.num_candidates=2.5"], "sampling.num_candidates=2.5: sampling.num_candidates is an integer (default 50)"),
    (["sampling.steps=1.5"], "sampling.steps=1.5: sampling.steps is an integer (default 20)"),
    (["torch_threads=100000"], "torch_threads=100000; expected at most"),
    (["--output", "poses.csv"], "--output poses.csv: predict writes JSON; expected a path ending in .json"),
])
def test_predict_refuses_what_it_used_to_take_silently(objects, capsys, args, message):
    output = [] if "--output" in args else ["--output", "poses.json"]
    assert main(["predict", "--input", "objs.npz", *output, *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert sorted(p.name for p in objects.iterdir()) == ["objs.npz"]


def test_an_empty_checkpoint_says_so(objects, capsys):
    (objects / "empty.ckpt").write_bytes(b"")
    assert main(["predict", "--ckpt", "empty.ckpt", "--input", "objs.npz", "--output", "p.json"]) == 2
    assert "checkpoint empty.ckpt is empty (0 bytes)" in capsys.readouterr().err


def test_predict_refuses_a_baseline_with_where_baselines_belong(objects, capsys):
    assert main(["predict", "--ckpt", "baseline:centroid", "--input", "objs.npz", "--output", "p.json"]) == 2
    assert "predict needs a model" in capsys.readouterr().err and not (objects / "p.json").exists()


def test_data_info_of_a_missing_folder_says_it_does_not_exist(tmp_path, capsys):
    assert main(["data", "info", f"data.root={tmp_path / 'nowhere'}"]) == 2
    assert f"data.root={tmp_path / 'nowhere'} does not exist" in capsys.readouterr().err


def test_a_misspelt_ranker_lists_every_ranker_scorer_included(capsys):
    assert main(["eval", "ckpt=bundled", "ranker=valu"]) == 2
    err = capsys.readouterr().err
    assert "available: auto, box_fit, none, oracle, random, scorer, value" in err


@pytest.mark.parametrize(("scale", "message"), [
    (0.001, "m from the camera; expected an object at least 0.05 m away: are the points metres"),
])
def test_a_cloud_in_a_smaller_unit_is_refused(scale, message):
    from rfmpose.api import InputError, validate_points

    rng = np.random.default_rng(0)
    cloud = (rng.normal(0, 0.04, (300, 3)) + [0.1, 0.0, 0.8]) * scale
    with pytest.raises(InputError, match=message):
        validate_points(cloud)
    tiny_far = rng.normal(0, 0.001, (300, 3)) + [0.0, 0.0, 0.8]  # a 2 mm blob at 0.8 m
    with pytest.raises(InputError, match="an object spans at least 0.005 m"):
        validate_points(tiny_far)
    validate_points(rng.normal(0, 0.04, (300, 3)) + [0.1, 0.0, 0.8])  # metres: accepted


def test_a_depth_png_holding_metres_is_refused(tmp_path, capsys):
    from PIL import Image

    depth = np.zeros((48, 64), np.uint16)
    depth[10:30, 20:40] = 1  # 1 "mm": a depth of one metre written in metres
    mask = np.zeros((48, 64), np.uint8)
    mask[10:30, 20:40] = 1
    Image.fromarray(depth).save(tmp_path / "d.png")
    Image.fromarray(mask).save(tmp_path / "m.png")
    code = main(["predict", "--depth", str(tmp_path / "d.png"), "--mask", str(tmp_path / "m.png"),
                 "--intrinsics", "60,60,32,24", "--category", "mug", "--output", str(tmp_path / "p.json")])
    assert code == 2
    err = capsys.readouterr().err
    assert "the cloud is 0.001 m from the camera; expected an object at least 0.05 m away" in err, err
    assert not (tmp_path / "p.json").exists()


@pytest.mark.parametrize(("override", "message"), [
    ("+eval.maxbatches=2", "+eval.maxbatches=2: eval has no key 'maxbatches'; its keys: device, iou, map, max_batches"),
    ("+sampling.stepz=2", "+sampling.stepz=2: sampling has no key 'stepz'; its keys: keep_ratio"),
    ("++track.initt=detect", "++track.initt=detect: track has no key 'initt'"),
    ("+data.world.familys=train", "+data.world.familys=train: data.world has no key 'familys'"),
])
def test_a_misspelt_appended_key_is_an_error(tmp_path, capsys, override, message):
    assert main(["eval", "ckpt=bundled", override, f"run_dir={tmp_path / 'run'}"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


@pytest.mark.parametrize(("override", "message"), [
    ("data.batch_size=2.5", "data.batch_size=2.5: data.batch_size is an integer (default 32); got 2.5"),
    ("data.num_points=100.5", "data.num_points is an integer (default 512); got 100.5"),
    ("seed=1.5", "seed=1.5: seed is an integer (default 0); got 1.5"),
    ("eval.max_batches=2.5", "eval.max_batches=2.5; expected an integer >= 1"),
    ("+calibrate.splt=val", "+calibrate.splt=val: calibrate has no key 'splt'"),
    ("eval.iou=spd", "eval.iou='spd'; expected one of catre, nocs"),
])
def test_integer_and_closed_choice_settings_are_checked_before_the_run(tmp_path, capsys, override, message):
    """Integers are integers everywhere: a fraction is refused, not truncated."""
    assert main(["eval", "ckpt=bundled", override, f"run_dir={tmp_path / 'run'}"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "run").exists()


def test_a_components_own_option_may_still_be_appended():
    from rfmpose.cli import compose_config

    cfg = compose_config("fit", ["+data.train_mask_noise.dilation=0.1"], check=["+data.train_mask_noise.dilation=0.1"])
    assert cfg.data.train_mask_noise.dilation == 0.1


def test_a_run_dir_that_is_a_file_is_a_one_line_error(tmp_path, capsys):
    target = tmp_path / "notes.txt"
    target.write_text("mine")
    assert main(["eval", "ckpt=bundled", f"run_dir={target}"]) == 2
    err = capsys.readouterr().err
    assert f"run_dir={target} is a file; expected a folder" in err and err.count("\n") == 1
    assert target.read_text() == "mine"


@pytest.mark.parametrize("where", ["under_a_file", "proc"])
def test_a_run_dir_that_cannot_be_made_is_a_one_line_error(tmp_path, capsys, where):
    target = tmp_path / "notes.txt"
    target.write_text("mine")
    run_dir = {"under_a_file": target / "sub", "proc": "/proc/rfmpose_run"}[where]
    assert main(["eval", "ckpt=baseline:centroid", f"run_dir={run_dir}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert {"under_a_file": f"run_dir={run_dir}: {target} is a file, so no folder can be made in it",
            "proc": f"run_dir={run_dir}: cannot make the folder ("}[where] in err
    assert target.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_a_cloud_behind_the_camera_is_refused_by_the_api_and_predict(objects, capsys):
    """An OpenGL camera looks down -z: its clouds have z < 0, which gives a pose behind the camera."""
    from rfmpose import PoseEstimator
    from rfmpose.api import InputError, validate_points

    rng = np.random.default_rng(0)
    opencv = rng.normal(0, 0.04, (300, 3)) + [0.1, 0.0, 0.8]
    opengl = opencv * [1, -1, -1]
    message = ("the cloud is behind the camera (median z = -0.8 m); rfmpose's camera frame is OpenCV's (x right, "
               "y down, z forward: an object in view has z > 0): a cloud in OpenGL's frame (y up, looking down -z) "
               "converts by flipping y and z, points * [1, -1, -1]")
    with pytest.raises(InputError, match=r"^points: " + re.escape(message)):
        validate_points(opengl)
    validate_points(opengl * [1, -1, -1])  # converted: accepted
    with pytest.raises(InputError, match=r"^points: the cloud is behind the camera"):
        PoseEstimator.from_checkpoint().estimate(opengl, "mug")
    np.save("gl.npy", opengl)
    assert main(["predict", "--input", "gl.npy", "--category", "mug", "--output", "p.json"]) == 2
    err = capsys.readouterr().err
    assert err == f"rfmpose predict: error: object 0: {message}\n"
    assert not (objects / "p.json").exists()


@pytest.mark.parametrize(("task", "override", "message"), [
    ("predict", "+seeed=3", "+seeed=3: the config has no key 'seeed'; its keys: aggregator, backend,"),
    ("predict", "+predict.candidats=true", "+predict.candidats=true: predict has no key 'candidats'; its keys: "
                                           "bop_image, bop_obj_ids, bop_scene, candidates, category, ckpt"),
    ("predict", "+encoder.widht=3", "+encoder.widht=3: encoder has no key 'widht'; its keys: input_scale, name, widths"),
    ("predict", "++ranker.topk=3", "++ranker.topk=3: ranker has no key 'topk'; its keys: margin, name"),
    ("track", "+seeed=3", "+seeed=3: the config has no key 'seeed'"),
    ("track", "+cloud_filter.factr=2", "+cloud_filter.factr=2: cloud_filter has no key 'factr'; its keys: factor"),
    ("calibrate", "+calibrate.l3=0.1", "+calibrate.l3=0.1: calibrate has no key 'l3'"),
    ("fit", "+seeed=3", "+seeed=3: the config has no key 'seeed'"),
    ("fit", "+data.mask_noise.dilatoin=0.1", "+data.mask_noise.dilatoin=0.1: data.mask_noise has no key 'dilatoin'; "
                                            "its keys: closing, cut_max,"),
])
def test_a_misspelt_appended_key_is_an_error_in_every_task(objects, capsys, task, override, message):
    # with arguments that end each run at once should the key be taken (no --seq, no checkpoint, no world)
    args = {"predict": ["--input", "objs.npz", "--output", "p.json"], "track": ["run_dir=run"],
            "calibrate": ["run_dir=run", "data.root=nowhere"], "fit": ["run_dir=run", "init_from=nowhere.ckpt"]}[task]
    assert main([task, *args, override]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert sorted(p.name for p in objects.iterdir()) == ["objs.npz"]


@pytest.mark.parametrize("override", ["+predict.candidates=true", "+cloud_filter.factor=2.0",
                                      "+data.train_mask_noise.dilation=0.1", "++seed=3"])
def test_appended_keys_that_something_reads_still_compose(override):
    from rfmpose.cli import compose_config

    compose_config("predict", [override], check=[override])
