"""Fixtures of the viewer tests: a tiny checkpoint and tiny runs of eval (with and without
candidates), predict and track on the tiny world, each made once per session by the real CLI."""

from __future__ import annotations

import shutil

import lightning
import numpy as np
import pytest
import torch

from rfmpose.cli import main
from viewer_helpers import FAST, K


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory):
    """A stage=fm checkpoint of a small untrained model with a size head (non-zero last layers,
    so that its candidates differ)."""
    from rfmpose.training.fm import FlowMatchingModule

    torch.manual_seed(0)
    fm = FlowMatchingModule({"encoder": {"name": "pointnet", "widths": [16, 32, 64]},
                             "velocity": {"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32},
                             "size_head": {"name": "mlp", "hidden_dim": 32}},
                            loss={"repeats": 2}, optim={"ema_decay": 0.9})
    with torch.no_grad():
        for p in fm.ema_net.parameters():
            if torch.count_nonzero(p) == 0:
                p.normal_(0.0, 0.05)
    path = tmp_path_factory.mktemp("viewer_ckpt") / "fm.ckpt"
    torch.save({"hyper_parameters": dict(fm.hparams), "state_dict": fm.state_dict(),
                "pytorch-lightning_version": lightning.__version__, "rfmpose": {"stage": "fm"}}, path)
    return path


def _run(args):
    assert main(args) == 0, args


@pytest.fixture(scope="session")
def eval_run(tiny_world, tiny_ckpt, tmp_path_factory):
    """An eval run folder of the tiny world's test split, candidates saved (box-fit ranking)."""
    run = tmp_path_factory.mktemp("viewer_eval")
    _run(["eval", f"ckpt={tiny_ckpt}", "data=synth_tiny", "ranker=box_fit", "eval.save_candidates=true",
          "eval.map=false", f"run_dir={run}", *FAST])
    return run


@pytest.fixture(scope="session")
def eval_run_without_candidates(eval_run, tmp_path_factory):
    """A copy of ``eval_run`` without its candidates file (as a default eval writes it)."""
    run = tmp_path_factory.mktemp("viewer_eval_plain") / "run"
    shutil.copytree(eval_run, run)
    (run / "candidates.npz").unlink()
    return run


@pytest.fixture(scope="session")
def track_run(tiny_world, tiny_ckpt, tmp_path_factory):
    """A track run folder of the tiny world's 6-frame sequence."""
    run = tmp_path_factory.mktemp("viewer_track")
    _run(["track", "--seq", str(tiny_world / "seq" / "scene_1"), f"ckpt={tiny_ckpt}", f"run_dir={run}",
          "track.num_candidates=3", "track.steps=2", *FAST])
    return run


@pytest.fixture(scope="session")
def predict_output(tiny_ckpt, tmp_path_factory):
    """The JSON of ``rfmpose predict --candidates`` on two blobs, and its candidates file."""
    folder = tmp_path_factory.mktemp("viewer_predict")
    rng = np.random.default_rng(0)
    points = np.stack([rng.normal(size=(300, 3)) * 0.04 + centre for centre in ((0.1, 0, 0.8), (-0.1, 0, 0.9))])
    np.savez(folder / "clouds.npz", points=points.astype(np.float32), category=np.array(["mug", "bowl"]))
    out = folder / "poses.json"
    _run(["predict", "--input", str(folder / "clouds.npz"), "--ckpt", str(tiny_ckpt), "--output", str(out),
          "--candidates", f"sampling.num_candidates={K}", "sampling.steps=2"])
    return out
