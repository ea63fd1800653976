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
