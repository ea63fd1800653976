"""Bad input to ``rfmpose view`` (and to the candidates flags) is a one-line error, exit code 2."""

from __future__ import annotations

import socket
import sys

import pytest

from rfmpose.cli import main


def _one_line_error(args, capsys) -> str:
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"rfmpose {args[0]}: error: ")
    return err


def test_a_folder_that_is_not_a_run(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("x")
    err = _one_line_error(["view", str(tmp_path)], capsys)
    assert str(tmp_path) in err and "predictions.jsonl" in err and "track.jsonl" in err
    err = _one_line_error(["view", str(tmp_path / "nope")], capsys)
    assert f"{tmp_path / 'nope'} does not exist" in err
    err = _one_line_error(["view", str(tmp_path / "notes.txt")], capsys)
    assert "notes.txt" in err and ".json" in err


def test_an_eval_run_without_candidates_says_how_to_get_them(eval_run_without_candidates, capsys):
    err = _one_line_error(["view", str(eval_run_without_candidates)], capsys)
    assert "has no candidates.npz" in err and "eval.save_candidates=true" in err and "rfmpose eval ckpt=" in err


def test_a_predict_output_without_candidates_says_how_to_get_them(predict_output, tmp_path, capsys):
    plain = tmp_path / "plain.json"
    plain.write_text(predict_output.read_text())
    err = _one_line_error(["view", str(plain)], capsys)
    assert "plain.candidates.npz" in err and "--candidates" in err


def test_a_port_in_use(eval_run, capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        err = _one_line_error(["view", str(eval_run), "--port", str(port)], capsys)
    assert f"port {port} on 127.0.0.1 is in use" in err and "--port 0" in err


@pytest.mark.parametrize("args, named", [
    (["--object", "999"], "--object 999"),
    (["--frame", "-1"], "--frame -1"),
    (["--max-rot-err", "0"], "--max-rot-err 0"),
    (["--points", "0"], "--points 0"),
    (["--screenshot", "out.jpg"], "expected a .png"),
    (["--screenshot", "x.png", "--size", "big"], "--size 'big'"),
    (["--input", "clouds.npz"], "not both"),
])
def test_bad_options(args, named, eval_run, capsys):
    err = _one_line_error(["view", str(eval_run), *args], capsys)
    assert named in err


def test_nothing_to_view(capsys):
    err = _one_line_error(["view"], capsys)
    assert "PATH" in err and "--input" in err


def test_a_screenshot_without_chromium(eval_run, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RFMPOSE_CHROMIUM", str(tmp_path / "no-chromium"))
    err = _one_line_error(["view", str(eval_run), "--screenshot", str(tmp_path / "a.png")], capsys)
    assert "no Chromium found" in err and "apt-get install chromium" in err
    assert not (tmp_path / "a.png").exists()


def test_without_viser_it_says_how_to_install_it(eval_run, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "viser", None)  # `import viser` now fails as if not installed
    err = _one_line_error(["view", str(eval_run)], capsys)
    assert "needs viser" in err and "pip install 'rfmpose[viewer]'" in err


def test_saving_candidates_of_a_baseline_is_refused(tiny_world, tmp_path, capsys):
    err = _one_line_error(["eval", "ckpt=baseline:centroid", "data=synth_tiny", "eval.save_candidates=true",
                           f"run_dir={tmp_path}"], capsys)
    assert "eval.save_candidates=true" in err and "baseline" in err
    assert not (tmp_path / "candidates.npz").exists()


@pytest.mark.parametrize("corrupt", ["info_not_json", "info_a_list", "R_shape", "offsets"])
def test_a_corrupt_candidates_file_is_a_one_line_error(eval_run, tmp_path, corrupt):
    import json

    import numpy as np

    from rfmpose.errors import UserError
    from rfmpose.viewer.candidates import read_candidates

    with np.load(eval_run / "candidates.npz", allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    if corrupt == "info_not_json":
        arrays["info"] = np.array("{not json")
    elif corrupt == "info_a_list":
        arrays["info"] = np.array(json.dumps([1, 2]))
    elif corrupt == "R_shape":
        arrays["R"] = arrays["R"][:, :, :2]
    else:
        arrays["offsets"] = arrays["offsets"][::-1].copy()
    path = tmp_path / "candidates.npz"
    np.savez(path, **arrays)
    with pytest.raises(UserError, match=str(path)) as info:
        read_candidates(path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("score", [1], 'its info\'s score is [1]; expected a string or null'),
    ("keep_ratio", "<b>x</b>", 'its info\'s keep_ratio is "<b>x</b>"; expected a number or null'),
    ("keep_ratio", True, "its info's keep_ratio is true; expected a number or null"),
    ("num_candidates", {"k": 1}, 'its info\'s num_candidates is {"k": 1}; expected an integer'),
])
def test_candidates_info_of_the_wrong_types_is_a_one_line_error_naming_the_field(eval_run, tmp_path, field, value,
                                                                                 expected):
    """Valid JSON of the wrong types (a list as the score kind, markup as rho) used to end the
    viewer in a TypeError / ValueError; the reader refuses it, naming the file and the field."""
    import json
    import shutil

    import numpy as np

    from rfmpose.errors import UserError
    from rfmpose.viewer.app import legend_html, panel_markdown
    from rfmpose.viewer.runs import load_run

    run = tmp_path / "run"
    shutil.copytree(eval_run, run)
    with np.load(run / "candidates.npz", allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    info = json.loads(str(arrays["info"]))
    arrays["info"] = np.array(json.dumps({**info, field: value}))
    np.savez(run / "candidates.npz", **arrays)
    with pytest.raises(UserError) as raised:
        view = load_run(run)
        panel_markdown(view), legend_html(view)  # where the wrong types used to fail
    assert str(raised.value).startswith(f"{run / 'candidates.npz'}: {expected} in a candidates.npz written by")
    assert "\n" not in str(raised.value)
