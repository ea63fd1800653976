"""Shared fixtures of the tracking tests: a tiny untrained FM model (the PoseModel tracking runs),
its checkpoint, and the tiny world's 6-frame sequence read once at 64 points per object."""

from __future__ import annotations

import lightning
import pytest
import torch

from rfmpose.data.sequences import FrameSource
from rfmpose.training.fm import FlowMatchingModule

NUM_POINTS = 64


@pytest.fixture(scope="session")
def seq_dir(tiny_world):
    return tiny_world / "seq" / "scene_1"


@pytest.fixture(scope="session")
def frames(seq_dir):
    """The sequence's frames (SequenceFrame list), read once."""
    return list(FrameSource(seq_dir, num_points=NUM_POINTS))


@pytest.fixture(scope="session")
def fm_module():
    torch.manual_seed(0)
    return FlowMatchingModule({"encoder": {"name": "pointnet"}}, loss={"repeats": 2}, optim={"ema_decay": 0.9}).eval()


@pytest.fixture(scope="session")
def fm(fm_module):
    """The PoseModel of ``fm_module`` that inference uses (its moving average), as its
    checkpoint ``fm_ckpt`` loads."""
    return fm_module.inference_net.eval()


@pytest.fixture(scope="session")
def fm_ckpt(fm_module, tmp_path_factory):
    """A stage=fm checkpoint of ``fm_module``, as tests/training/test_ppo.py saves one."""
    path = tmp_path_factory.mktemp("track_ckpt") / "fm.ckpt"
    torch.save({"hyper_parameters": dict(fm_module.hparams), "state_dict": fm_module.state_dict(),
                "pytorch-lightning_version": lightning.__version__, "rfmpose": {"stage": "fm"}}, path)
    return path
