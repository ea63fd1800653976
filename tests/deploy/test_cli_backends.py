"""``backend=`` on the command line: eval, predict and track give the torch backend's poses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rfmpose.cli import main

SAMPLING = ["sampling.num_candidates=6", "sampling.steps=3"]


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def _close(a, b, keys):
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        for key in keys:
            assert np.allclose(x[key], y[key], atol=1e-4), key


@pytest.mark.parametrize("backend", ["fused", "onnx"])
def test_eval(tiny_world, fm_ckpt, tmp_path, backend):
    runs = {}
    for name in ("torch", backend):
        run = tmp_path / name
        assert main(["eval", f"ckpt={fm_ckpt}", "data=synth_tiny", f"run_dir={run}", "eval.map=false",
                     f"backend={name}", *SAMPLING]) == 0
        runs[name] = _lines(run / "predictions.jsonl")
    _close(runs[backend], runs["torch"], ("R_pred", "t_pred", "size_pred"))


def test_predict(tmp_path, ppo_ckpt):
    rng = np.random.default_rng(0)
    np.savez(tmp_path / "in.npz", points=(rng.normal(size=(2, 300, 3)) * 0.05 + [0, 0, 0.9]).astype(np.float32),
             category=np.array(["mug", "can"]))
    outs = {}
    for name in ("torch", "onnx"):
        out = tmp_path / f"{name}.json"
        assert main(["predict", "--ckpt", str(ppo_ckpt), "--input", str(tmp_path / "in.npz"), "--output", str(out),
                     f"backend={name}", *SAMPLING]) == 0
        outs[name] = json.loads(out.read_text())
    _close(outs["onnx"], outs["torch"], ("R", "t", "size"))


def test_track(tiny_world, ppo_ckpt, tmp_path):
    seq = tiny_world / "seq" / "scene_1"
    runs = {}
    for name in ("torch", "onnx"):
        run = tmp_path / name
        assert main(["track", "--seq", str(seq), f"ckpt={ppo_ckpt}", f"run_dir={run}", "data.num_points=64",
                     "track.num_candidates=4", "track.steps=2", f"backend={name}", *SAMPLING]) == 0
        runs[name] = _lines(run / "track.jsonl")
    _close(runs["onnx"], runs["torch"], ("R", "t"))


def test_a_bad_backend_is_a_one_line_error(fm_ckpt, tmp_path, capsys):
    rng = np.random.default_rng(1)
    np.save(tmp_path / "x.npy", (rng.normal(size=(100, 3)) * 0.05 + [0, 0, 0.9]).astype(np.float32))
    assert main(["predict", "--ckpt", str(fm_ckpt), "--input", str(tmp_path / "x.npy"), "--category", "mug",
                 "--output", str(tmp_path / "o.json"), "backend=tensorrt"]) == 2
    err = capsys.readouterr().err
    assert "backend='tensorrt'; expected one of torch, fused, compiled, onnx" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "o.json").exists()
