"""Helpers of the deployment tests: the tiny model spec, checkpoint saving and test clouds."""

from __future__ import annotations

import lightning
import torch

TINY = {"encoder": {"name": "pointnet", "widths": [16, 32, 64]},
        "velocity": {"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32},
        "cloud_filter": "trim"}  # what a default-trained model carries


def save(module, path, stage):
    """Save ``module`` the way Lightning's trainer does (hyper-parameters, state, rfmpose mark)."""
    torch.save({"hyper_parameters": dict(module.hparams), "state_dict": module.state_dict(),
                "pytorch-lightning_version": lightning.__version__, "rfmpose": {"stage": stage}}, path)
    return path


def clouds(b=3, n=128, seed=0):
    """``b`` blobs of ``n`` points 0.8 m in front of the camera."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.1, 0.8])
