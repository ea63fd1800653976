"""Helpers of the API and CLI tests: tiny FM modules saved as ``rfmpose fit`` saves them, clouds."""

from __future__ import annotations

import lightning
import numpy as np
import pytest
import torch

TINY_ENCODER = {"name": "pointnet", "widths": [16, 32, 64]}
TINY_VELOCITY = {"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32}


def save_module(module, path, stage, **extra_meta):
    """Save ``module`` the way Lightning's trainer does (hyper-parameters, state, rfmpose mark)."""
    torch.save({"hyper_parameters": dict(module.hparams), "state_dict": module.state_dict(),
                "pytorch-lightning_version": lightning.__version__,
                "rfmpose": {"stage": stage, **extra_meta}}, path)
    return path


def tiny_fm():
    from rfmpose.training.fm import FlowMatchingModule

    torch.manual_seed(0)
    fm = FlowMatchingModule({"encoder": TINY_ENCODER, "velocity": TINY_VELOCITY}, loss={"repeats": 2},
                            optim={"ema_decay": 0.9})
    # Non-zero last layers, so the velocity depends on the cloud and the pose (an untrained
    # network has zero-initialised heads and would return the prior draws unchanged).
    with torch.no_grad():
        for p in fm.ema_net.parameters():
            if torch.count_nonzero(p) == 0:
                p.normal_(0.0, 0.01)
    return fm


def cloud(n, centre=(0.0, 0.0, 1.0), seed=0, radius=0.05):
    """``n`` points of a blob of ``radius`` metres around ``centre``."""
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)) * radius + np.asarray(centre)).astype(np.float32)


def assert_rotation(R):
    R = np.asarray(R, dtype=np.float64)
    assert R.shape == (3, 3)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-4)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-4)
