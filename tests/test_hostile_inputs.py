"""Hostile checkpoints through every door: ``rfmpose eval ckpt=``, ``rfmpose predict --ckpt``,
``PoseEstimator.from_checkpoint``, ``rfmpose fit stage=ppo init_from=``, ``stage.resume=`` and
``rfmpose track ckpt=``; a pickle payload never runs.

Each answers one line, ``rfmpose <task>: error: checkpoint PATH ...`` (exit 2) or a
``UserError``, and leaves a previous output where it was.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from rfmpose import PoseEstimator
from rfmpose.cli import main
from rfmpose.errors import UserError


class Payload:
    """Unpickling this creates the file ``marker``: a stand-in for a checkpoint that runs code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _write(kind: str, path):
    if kind == "payload":
        torch.save({"rfmpose": {"stage": "fm"}, "state_dict": {}, "hyper_parameters": {"x": Payload(path.parent / "RAN")},
                    "loops": {}, "optimizer_states": []}, path)
        with pytest.raises(pickle.UnpicklingError):
            torch.load(path, weights_only=True)  # the premise: torch's safe reader refuses it
    elif kind == "ppo-as-fm":
        torch.save({"rfmpose": {"stage": "ppo"}, "state_dict": {}, "hyper_parameters": {}}, path)
    elif kind == "truncated":
        torch.save({"rfmpose": {"stage": "fm"}, "state_dict": {"w": torch.ones(2000)}}, path)
        path.write_bytes(path.read_bytes()[:4000])
    elif kind == "random-bytes":
        path.write_bytes(np.random.default_rng(0).bytes(5000))
    elif kind == "tensor":
        torch.save(torch.ones(3), path)
    elif kind == "text":
        path.write_text("not a checkpoint\n")
    return path


MESSAGES = {
    "ppo-as-fm": "expected a stage=fm checkpoint, got stage 'ppo'",
    "truncated": "cannot be read",
    "random-bytes": "cannot be read",
    "tensor": "is not an rfmpose checkpoint (no 'rfmpose' entry with the stage)",
    "text": "cannot be read",
    "payload": "holds Python objects that are not plain data",
}
FILES = ["truncated", "random-bytes", "tensor", "text", "payload"]


def _one_line_error(capsys, task: str, message: str) -> None:
    err = capsys.readouterr().err
    assert err.startswith(f"rfmpose {task}: error: ") and err.count("\n") == 1, err
    assert message in err, err
    assert "Traceback" not in err


@pytest.mark.parametrize("kind", FILES)
def test_eval_with_a_hostile_checkpoint(tmp_path, capsys, kind):
    ckpt = _write(kind, tmp_path / "bad.ckpt")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.json").write_text("previous\n")
    assert main(["eval", f"ckpt={ckpt}", f"run_dir={run_dir}"]) == 2
    _one_line_error(capsys, "eval", f"checkpoint {ckpt} {MESSAGES[kind]}")
    assert (run_dir / "metrics.json").read_text() == "previous\n"
    assert not (run_dir / "predictions.jsonl").exists()


@pytest.mark.parametrize("kind", FILES)
def test_predict_with_a_hostile_checkpoint(tmp_path, capsys, kind):
    ckpt = _write(kind, tmp_path / "bad.ckpt")
    np.save(tmp_path / "c.npy", (np.random.default_rng(0).normal(size=(100, 3)) * 0.05 + [0, 0, 0.7]).astype(np.float32))
    out = tmp_path / "poses.json"
    out.write_text("previous\n")
    code = main(["predict", "--ckpt", str(ckpt), "--input", str(tmp_path / "c.npy"), "--category", "mug",
                 "--output", str(out)])
    assert code == 2
    _one_line_error(capsys, "predict", f"checkpoint {ckpt} {MESSAGES[kind]}")
    assert out.read_text() == "previous\n" and sorted(p.name for p in tmp_path.iterdir()) == ["bad.ckpt", "c.npy", "poses.json"]


@pytest.mark.parametrize("kind", FILES)
def test_pose_estimator_with_a_hostile_checkpoint(tmp_path, kind):
    ckpt = _write(kind, tmp_path / "bad.ckpt")
    with pytest.raises(UserError, match=f"checkpoint {ckpt} ") as info:
        PoseEstimator.from_checkpoint(ckpt)
    assert MESSAGES[kind] in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("kind", ["ppo-as-fm", "truncated", "random-bytes", "tensor", "payload"])
def test_init_from_a_hostile_checkpoint(tmp_path, capsys, kind):
    ckpt = _write(kind, tmp_path / "bad.ckpt")
    code = main(["fit", "stage=ppo", "debug=fast", f"init_from={ckpt}", f"output_root={tmp_path / 'out'}"])
    assert code == 2
    _one_line_error(capsys, "fit", MESSAGES[kind])
    assert not (tmp_path / "out").exists()  # refused before the run folder was made
    assert not (tmp_path / "RAN").exists()


def test_a_pickle_payload_never_runs_through_any_entry_point(tiny_world, tmp_path, capsys):
    ckpt = _write("payload", tmp_path / "evil.ckpt")
    np.save(tmp_path / "c.npy", (np.random.default_rng(0).normal(size=(100, 3)) * 0.05 + [0, 0, 0.7]).astype(np.float32))
    runs = {
        "predict": ["predict", "--ckpt", str(ckpt), "--input", str(tmp_path / "c.npy"), "--category", "mug",
                    "--output", str(tmp_path / "p.json")],
        "eval": ["eval", f"ckpt={ckpt}", "debug=fast", f"run_dir={tmp_path / 'eval'}"],
        "track": ["track", "--seq", str(next((tiny_world / "seq").iterdir())), f"ckpt={ckpt}", f"run_dir={tmp_path / 'trk'}"],
        "fit": ["fit", "stage=ppo", "debug=fast", f"init_from={ckpt}", f"run_dir={tmp_path / 'ppo'}"],
        "fit resume": ["fit", "stage=fm", "debug=fast", f"stage.resume={ckpt}", f"run_dir={tmp_path / 'fm'}"],
    }
    for name, argv in runs.items():
        assert main(argv) == 2, name
        _one_line_error(capsys, name.split()[0], f"checkpoint {ckpt} holds Python objects")
    with pytest.raises(UserError, match="holds Python objects"):
        PoseEstimator.from_checkpoint(ckpt)
    assert not (tmp_path / "RAN").exists()


def test_init_from_an_fm_checkpoint_without_weights_is_a_one_line_error(tmp_path, capsys):
    ckpt = tmp_path / "fm_meta_only.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}}, ckpt)
    assert main(["fit", "stage=ppo", "debug=fast", f"init_from={ckpt}", f"output_root={tmp_path}"]) == 2
    _one_line_error(capsys, "fit", f"init_from={ckpt}")


def test_resume_from_a_corrupt_checkpoint_is_a_one_line_error(tiny_world, tmp_path, capsys):
    ckpt = _write("random-bytes", tmp_path / "last.ckpt")
    assert main(["fit", "stage=fm", "debug=fast", f"stage.resume={ckpt}", f"output_root={tmp_path}"]) == 2
    _one_line_error(capsys, "fit", f"checkpoint {ckpt} cannot be read")


def test_resume_from_another_stage_or_an_exported_model_is_a_one_line_error(tiny_world, tmp_path, capsys):
    import lightning

    ppo = tmp_path / "ppo.ckpt"
    torch.save({"rfmpose": {"stage": "ppo"}, "state_dict": {}, "hyper_parameters": {},
                "pytorch-lightning_version": lightning.__version__}, ppo)
    assert main(["fit", "stage=fm", "debug=fast", f"stage.resume={ppo}", f"output_root={tmp_path}"]) == 2
    _one_line_error(capsys, "fit", "is a stage=ppo checkpoint; this run is stage=fm")
    exported = tmp_path / "exported.ckpt"
    torch.save({"rfmpose": {"stage": "fm"}, "state_dict": {}, "hyper_parameters": {},
                "pytorch-lightning_version": lightning.__version__}, exported)
    assert main(["fit", "stage=fm", "debug=fast", f"stage.resume={exported}", f"output_root={tmp_path}"]) == 2
    _one_line_error(capsys, "fit", "holds no training state")


def test_resume_with_another_encoder_is_refused_before_the_run_changes(tiny_world, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["fit", "stage=fm", "debug=fast", "trainer.limit_train_batches=1", f"run_dir={run}"]) == 0
    config = (run / "config.yaml").read_bytes()
    last = run / "checkpoints" / "last.ckpt"
    before = last.read_bytes()
    capsys.readouterr()
    code = main(["fit", "stage=fm", "debug=fast", "encoder=pointnet2", f"stage.resume={last}", f"run_dir={run}"])
    assert code == 2
    _one_line_error(capsys, "fit", f"stage.resume={last}: its weights do not fit the model this config builds")
    assert (run / "config.yaml").read_bytes() == config and last.read_bytes() == before


@pytest.mark.parametrize("value", ["-1", "0", "abc", "1.5"])
def test_bad_torch_threads_is_a_one_line_error(tmp_path, capsys, value):
    assert main(["eval", "ckpt=baseline:centroid", f"torch_threads={value}", f"run_dir={tmp_path / 'run'}"]) == 2
    _one_line_error(capsys, "eval", f"torch_threads={value!r}" if value == "abc" else "torch_threads=")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("task", ["eval", "track", "fit"])
def test_torch_threads_applies_to_every_task_and_is_restored(task, tmp_path, monkeypatch):
    import importlib

    import torch

    seen = []
    module = importlib.import_module(f"rfmpose.tasks.{task}")
    monkeypatch.setattr(module, "run", lambda cfg: seen.append(torch.get_num_threads()) or 0)
    monkeypatch.setattr(module, "check", lambda cfg: None, raising=False)
    before = torch.get_num_threads()
    assert main([task, "torch_threads=1", f"run_dir={tmp_path / 'run'}"]) == 0
    assert seen == [1] and torch.get_num_threads() == before
