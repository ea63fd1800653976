"""Settings and files that used to be taken silently or to crash: one-line errors, nothing written."""

from __future__ import annotations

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
    (["sampling.num_candidates=2.5"], "sampling.num_candidates=2.5; expected an integer >= 1"),
    (["sampling.steps=1.5"], "sampling.steps=1.5; expected an integer >= 1"),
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
