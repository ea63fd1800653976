"""Models by name (``ckpt=bundled``): resolution, plugins, and every place a checkpoint is taken."""

from __future__ import annotations

import json


from rfmpose import PoseEstimator, registry
from rfmpose.cli import main
from rfmpose.inference.checkpoints import load_pose_model
from rfmpose.inference.named_models import BUNDLED_MODEL, checkpoint_path, model_names


def test_bundled_names_the_packaged_checkpoint_and_a_file_wins_over_a_name(tmp_path, monkeypatch):
    assert checkpoint_path("bundled") == BUNDLED_MODEL == checkpoint_path("default")
    assert "bundled" in model_names()
    assert checkpoint_path("no_such_model").name == "no_such_model"  # left to the loader's message
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bundled").write_bytes(b"")
    assert checkpoint_path("bundled").resolve() == (tmp_path / "bundled").resolve()


def test_a_plugin_model_name_loads_everywhere_a_checkpoint_is_taken(fm_ckpt):
    registry.register("named_model", "test_flow")(lambda: fm_ckpt)
    try:
        model, info = load_pose_model("test_flow")
        assert info["path"] == str(fm_ckpt) and info["stage"] == "fm"
        est = PoseEstimator.from_checkpoint("test_flow", {"num_candidates": 4, "steps": 2})
        assert est.source == str(fm_ckpt)
    finally:
        registry.REGISTRY.unregister("named_model", "test_flow")


def test_eval_and_init_from_take_the_bundled_model_by_name(tiny_world, tmp_path, capsys):
    run = tmp_path / "ev"
    assert main(["eval", "ckpt=bundled", f"data.root={tiny_world}", "eval.max_batches=1",
                 "sampling.num_candidates=4", "sampling.steps=2", f"run_dir={run}"]) == 0
    assert json.loads((run / "metrics.json").read_text())["accuracy"]
    from rfmpose.cli import compose_config
    from rfmpose.training.fm import FlowMatchingModule

    module = FlowMatchingModule.from_config(compose_config("fit", ["stage=fm", "experiment=bundled", "init_from=bundled"]))
    assert module is not None


def test_an_unknown_name_is_a_one_line_error_that_suggests_the_names(tmp_path, capsys):
    assert main(["eval", "ckpt=bundeld", f"run_dir={tmp_path / 'x'}"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint bundeld does not exist" in err and "ckpt=bundled" in err
