"""``rfmpose export``: the folder it writes, what the graphs compute, and its refusals; the
standalone onnxruntime loop of docs/deployment.md."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from deploy_helpers import clouds

from rfmpose.cli import main
from rfmpose.export.folder import SETTINGS_FILE, read_settings
from rfmpose.export.onnx import OnnxNetworks
from rfmpose.export.torchscript import TorchScriptNetworks
from rfmpose.inference.checkpoints import load_pose_model

DOCS = Path(__file__).resolve().parents[2] / "docs" / "deployment.md"


def _estimate(model, networks, points, **kw):
    return model.estimate({"points": points}, {"num_candidates": 10, "steps": 4}, generator=torch.Generator().manual_seed(2), networks=networks, return_candidates=True, **kw)


@pytest.mark.parametrize("which", ["fm", "ppo", "scorer"])
def test_onnx_export_runs_like_the_model(tmp_path, fm_ckpt, ppo_ckpt, scorer_ckpt, which, capsys):
    ckpt = {"fm": fm_ckpt, "ppo": ppo_ckpt, "scorer": scorer_ckpt}[which]
    out = tmp_path / "deploy"
    assert main(["export", str(ckpt), "--format", "onnx", "--output", str(out), "--steps", "7"]) == 0
    assert f"-> {out}/" in capsys.readouterr().out
    settings = read_settings(out, "onnx")
    graphs = {"encoder", "velocity"} | ({"critic"} if which == "ppo" else {"scorer"} if which == "scorer" else set())
    assert set(settings["graphs"]) == graphs
    assert sorted(p.name for p in out.iterdir()) == sorted([SETTINGS_FILE] + [f"{g}.onnx" for g in graphs])
    assert settings["sampling"]["steps"] == 7 and settings["pose"]["dim"] == 9
    assert settings["sampling"]["step"] == "x <- x + dt * v(x, t_h)"
    assert settings["graphs"]["velocity"]["inputs"]["x"] == ["batch", "candidates", 9]
    assert settings["graphs"]["encoder"]["outputs"]["size"] == ["batch", 3]
    model = load_pose_model(ckpt)[0]
    points = clouds(5, 200)  # another batch size and point count than the export traced
    ref, got = _estimate(model, None, points), _estimate(model, OnnxNetworks.from_folder(out), points)
    for key, value in ref.items():
        assert torch.allclose(got[key].float(), value.float(), atol=1e-4), key
    if which == "ppo":
        assert settings["critic"]["num_points"] == 16 and "candidates_v_rot" in got
    if which == "scorer":
        assert settings["scorer"]["num_points"] == 16 and "candidates_s_rot" in got


def test_torchscript_export_runs_like_the_model(tmp_path, ppo_ckpt):
    out = tmp_path / "ts"
    assert main(["export", str(ppo_ckpt), "--format", "torchscript", "--output", str(out)]) == 0
    settings = read_settings(out, "torchscript")
    files = {name: (out / g["file"]).read_bytes() for name, g in settings["graphs"].items()}
    nets = TorchScriptNetworks(files, list(settings["graphs"]["encoder"]["outputs"]))
    model = load_pose_model(ppo_ckpt)[0]
    points = clouds(4, 128)
    ref, got = _estimate(model, None, points), _estimate(model, nets, points)
    for key, value in ref.items():
        assert torch.allclose(got[key].float(), value.float(), atol=1e-5), key


def test_a_second_export_replaces_the_first_whole(tmp_path, fm_ckpt, ppo_ckpt):
    out = tmp_path / "deploy"
    assert main(["export", str(ppo_ckpt), "--output", str(out)]) == 0
    assert (out / "critic.onnx").is_file()
    assert main(["export", str(fm_ckpt), "--output", str(out)]) == 0
    assert not (out / "critic.onnx").exists()  # nothing of the first export is left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deploy"]  # no staging folders


def test_re_export_keeps_files_that_are_not_the_exports_and_cleans_killed_staging(tmp_path, fm_ckpt, capsys):
    """An earlier export holding a file of the user's is refused (replacing it would delete the
    file); the staging folders a killed export left (a dead process's) are removed by the next."""
    import subprocess

    out = tmp_path / "deploy"
    assert main(["export", str(fm_ckpt), "--output", str(out)]) == 0
    (out / "notes.txt").write_text("mine\n")
    capsys.readouterr()
    assert main(["export", str(fm_ckpt), "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "notes.txt" in err and "would delete" in err
    assert (out / "notes.txt").read_text() == "mine\n"
    (out / "notes.txt").unlink()
    dead = subprocess.Popen(["true"])  # a process id that is no longer alive
    dead.wait()
    stale = [tmp_path / f".deploy.partial-{dead.pid}", tmp_path / f".deploy.old-{dead.pid}"]
    for folder in stale:
        folder.mkdir()
    assert main(["export", str(fm_ckpt), "--output", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deploy"]


def test_a_failing_check_writes_nothing(tmp_path, fm_ckpt, monkeypatch, capsys):
    from rfmpose.export import onnx as onnx_export

    out = tmp_path / "deploy"
    assert main(["export", str(fm_ckpt), "--output", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(onnx_export.OnnxNetworks, "velocity", lambda self, x, t, cond: torch.zeros_like(x))
    assert main(["export", str(fm_ckpt), "--output", str(out), "--steps", "3"]) == 2
    assert "do not reproduce the model" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deploy"]


def test_an_export_onto_a_full_disk_is_a_one_line_error_and_keeps_the_earlier_export(tmp_path, fm_ckpt, monkeypatch,
                                                                                       capsys):
    import errno
    from pathlib import Path

    out = tmp_path / "deploy"
    assert main(["export", str(fm_ckpt), "--output", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real_write = Path.write_bytes

    def full_disk(self, data):
        if len(list(self.parent.iterdir())) >= 1:  # the second file: part of the export is staged
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(self, data)

    monkeypatch.setattr(Path, "write_bytes", full_disk)
    capsys.readouterr()
    assert main(["export", str(fm_ckpt), "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "No space left on device" in err and "left as it was" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deploy"]  # no staging folder left behind


@pytest.mark.parametrize("case, message", [
    ("missing", "does not exist"),
    ("file_output", "is a file; expected a folder"),
    ("foreign_folder", "is a folder with other files in it"),
    ("bad_steps", "--steps"),
])
def test_refusals_exit_2_and_write_nothing(tmp_path, fm_ckpt, case, message, capsys):
    ckpt, out = str(fm_ckpt), tmp_path / "out"
    extra = []
    if case == "missing":
        ckpt = str(tmp_path / "nope.ckpt")
    elif case == "file_output":
        out.write_text("keep me")
    elif case == "foreign_folder":
        out.mkdir()
        (out / "notes.txt").write_text("keep me")
    else:
        extra = ["--steps", "0"]
    listing = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(["export", ckpt, "--output", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rfmpose export: error: ") and message in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.rglob("*")) == listing


def test_a_folder_that_is_no_export_is_refused(tmp_path):
    from rfmpose.errors import UserError

    (tmp_path / SETTINGS_FILE).write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(UserError, match="is not an rfmpose onnx export"):
        OnnxNetworks.from_folder(tmp_path)
    with pytest.raises(UserError, match="is not a folder"):
        OnnxNetworks.from_folder(tmp_path / "none")


def _docs_snippet() -> str:
    text = DOCS.read_text(encoding="utf-8")
    section = text.split("## ONNX Runtime without rfmpose", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_standalone_onnxruntime_snippet_gives_the_torch_poses(tmp_path, fm_ckpt, monkeypatch):
    from rfmpose import PoseEstimator

    out = tmp_path / "default_model-onnx"
    assert main(["export", str(fm_ckpt), "--output", str(out), "--num-candidates", "10", "--steps", "6"]) == 0
    monkeypatch.chdir(tmp_path)
    code = _docs_snippet()
    imports = set(re.findall(r"^(?:import|from) (\w+)", code, re.M))
    assert imports == {"json", "pathlib", "numpy", "onnxruntime"}, imports
    namespace: dict = {}
    exec(compile(code, str(DOCS), "exec"), namespace)
    # the loop runs the filter of the JSON, the checkpoint's own: trim
    assert read_settings(out, "onnx")["cloud_filter"]["spec"] == "trim"
    est = PoseEstimator.from_checkpoint(fm_ckpt, {"num_candidates": 10, "steps": 6, "ranker": "none", "aggregator": "mean", "cloud_filter": None})
    points = clouds(1, est.num_points, seed=4)
    points[0, :20] += torch.tensor([0.0, 0.0, 2.0])  # mask bleed onto a wall 2 m behind: trimmed
    assert est.model.observe(points)[1].item() < 1.0
    g = torch.Generator().manual_seed(9)  # the prior draws of the first pass, then of the refinement pass
    passes = 1 + read_settings(out, "onnx")["sampling"]["refine"]["passes"]
    assert passes == 2
    prior = torch.stack([est.model.prior(points, 10, g) for _ in range(passes)])
    ref = est.model.estimate({"points": points}, {"num_candidates": 10, "steps": 6, "ranker": "none", "aggregator": "mean"}, generator=torch.Generator().manual_seed(9))
    R, t, size = namespace["estimate"](points[0].numpy(), x=prior.numpy())
    assert np.allclose(R, ref["R"][0].numpy(), atol=1e-4)
    assert np.allclose(t, ref["t"][0].numpy(), atol=1e-4)
    assert np.allclose(size, ref["size"][0].numpy(), atol=1e-5)
    R2, _, _ = namespace["estimate"](np.concatenate([points[0].numpy()] * 2))  # resampled, own prior
    assert np.allclose(R2 @ R2.T, np.eye(3), atol=1e-5)


@pytest.mark.parametrize("encoder", [{"name": "pcn", "first": [8, 16], "second": [16, 32]},
                                     {"name": "dgcnn", "k": 4, "edge_widths": [[8, 8], [8]], "widths": [32]}])
def test_every_encoder_exports_to_onnx(tmp_path, encoder):
    """The export checks the graphs' poses against torch and refuses to write otherwise."""
    from deploy_helpers import TINY, save

    from rfmpose.training.fm import FlowMatchingModule

    torch.manual_seed(0)
    fm = FlowMatchingModule(dict(TINY, encoder=encoder), loss={"repeats": 2}, optim={"ema_decay": 0.9})
    with torch.no_grad():
        for p in fm.ema_net.parameters():
            p.add_(torch.randn_like(p) * 0.05)  # non-zero heads: the poses depend on the graphs
    ckpt = save(fm, tmp_path / "fm.ckpt", "fm")
    assert main(["export", str(ckpt), "--output", str(tmp_path / "out")]) == 0
    assert read_settings(tmp_path / "out", "onnx")["model"]["encoder"]["name"] == encoder["name"]
