"""The command line, in process: help, dispatch, override errors, run folders."""

import os
import subprocess
import sys

import pytest

from rfmpose.cli import TASKS, compose_config, main, make_run_dir


def test_top_help_lists_every_task(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in TASKS:
        assert name in out


@pytest.mark.parametrize("task", list(TASKS))
def test_every_task_answers_help(task, capsys):
    args = [task, "--help"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert f"rfmpose {task}" in out


def test_help_does_not_import_torch_or_hydra():
    code = (
        "import sys; from rfmpose.cli import main; main(['--help']); main(['fit', '--help']); "
        "bad = [m for m in ('torch', 'hydra', 'lightning') if m in sys.modules]; "
        "assert not bad, bad"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_console_script_version():
    out = subprocess.run(["rfmpose", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("rfmpose ")


def test_unknown_task(capsys):
    assert main(["fitt"]) == 2
    err = capsys.readouterr().err
    assert "unknown task 'fitt'" in err and "did you mean fit" in err


def test_override_typo_is_one_line_error(capsys):
    assert main(["eval", "--cfg", "encodr=pointnet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "encodr" in err


def test_unknown_option_of_a_group_lists_the_available_ones(capsys):
    assert main(["eval", "--cfg", "aggregator=markly"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "markly" in err and "markley" in err


def test_cfg_prints_the_composed_config(capsys):
    assert main(["fit", "--cfg", "trainer=gpu", "seed=7"]) == 0
    out = capsys.readouterr().out
    assert "accelerator: gpu" in out and "seed: 7" in out and "task: fit" in out


def test_track_seq_becomes_an_override():
    cfg = compose_config("track", ["track.seq='/tmp/a b=c'"])
    assert cfg.track.seq == "/tmp/a b=c"


def test_run_dir_is_made_and_shared_with_children(tmp_path, monkeypatch):
    monkeypatch.delenv("RFMPOSE_RUN_DIR", raising=False)
    cfg = compose_config("eval", [f"output_root={tmp_path}"])
    run_dir = make_run_dir(cfg)
    assert os.path.isdir(run_dir) and run_dir.startswith(str(tmp_path))
    assert os.environ["RFMPOSE_RUN_DIR"] == run_dir
    other = make_run_dir(compose_config("eval", [f"output_root={tmp_path}"]))
    assert other != run_dir  # a later run in the same process gets its own folder
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("RFMPOSE_RUN_DIR", run_dir)
    child = make_run_dir(compose_config("eval", [f"output_root={tmp_path}"]))
    assert child == run_dir  # a DDP child re-launched from sys.argv lands in the parent's folder


def test_verbose_shows_the_traceback():
    with pytest.raises(Exception):
        main(["eval", "--verbose", "encodr=pointnet"])


@pytest.mark.parametrize("override, message", [
    ("optim.lr=abc", "optim.lr=abc: optim.lr is a number (default 0.001); got str 'abc'"),
    ("optim.lr=true", "optim.lr=true: optim.lr is a number (default 0.001); got bool True"),
    ("sampling.num_candidates=many", "sampling.num_candidates is an integer (default 50); got str 'many'"),
    ("optim.ema_warmup=maybe", "optim.ema_warmup is true or false (default true); got str 'maybe'"),
    ("loss.repeats=[1,2]", "loss.repeats is an integer (default 20); got list [1, 2]"),
    ("optim.nonexistent=1", "Could not override 'optim.nonexistent'. To append to your config use +optim.nonexistent=1"),
    ("encoder=nope", "Could not find 'encoder/nope'; available: dgcnn, pcn, pointnet, pointnet2"),
])
def test_config_overrides_of_the_wrong_type_or_key_are_one_line_errors(override, message, capsys):
    assert main(["fit", "--cfg", "stage=fm", override]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rfmpose fit: error: ") and err.count("\n") == 1, err
    assert message in err


def test_overrides_of_a_compatible_type_still_compose(capsys):
    ok = ["optim.lr=2e-3", "optim.ema_warmup=false", "trainer.devices=auto", "trainer.precision=16-mixed",
          "data.world.objects_per_scene=3", "data.root=/tmp/elsewhere", "+optim.new_key=abc", "seed=${oc.env:SEED,0}"]
    assert main(["fit", "--cfg", "stage=fm", *ok]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "lr: 0.002" in out and "devices: auto" in out


def test_eval_sampling_out_of_range_is_refused_before_any_output(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.json").write_text("previous\n")
    (run_dir / "config.yaml").write_text("previous: config\n")
    code = main(["eval", "ckpt=baseline:centroid", "sampling.num_candidates=-3", f"run_dir={run_dir}"])
    err = capsys.readouterr().err
    assert code == 2 and err.endswith("rfmpose eval: error: sampling.num_candidates=-3; expected an integer >= 1\n")
    assert (run_dir / "metrics.json").read_text() == "previous\n"
    assert (run_dir / "config.yaml").read_text() == "previous: config\n"
    assert not (run_dir / "predictions.jsonl").exists()


def test_eval_refinement_out_of_range_is_refused_before_any_output(tmp_path, capsys):
    run_dir = tmp_path / "run"
    code = main(["eval", "ckpt=baseline:centroid", "sampling.refine.start=1.5", f"run_dir={run_dir}"])
    err = capsys.readouterr().err
    assert code == 2 and err.endswith("rfmpose eval: error: sampling.refine.start=1.5; expected a number in (0, 1)\n")
    assert not (run_dir / "metrics.json").exists()
