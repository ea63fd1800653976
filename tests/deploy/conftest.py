"""Fixtures of the deployment tests: tiny stage-1, stage-2 and scorer checkpoints and their models."""

from __future__ import annotations

import pytest
import torch
from deploy_helpers import TINY, save


@pytest.fixture(scope="session")
def fm_ckpt(tmp_path_factory):
    """A tiny stage-1 checkpoint with a size head, its last layers non-zero (an untrained
    network's zero heads would return the prior draws unchanged)."""
    from rfmpose.training.fm import FlowMatchingModule

    torch.manual_seed(0)
    fm = FlowMatchingModule(dict(TINY, size_head={"name": "mlp", "hidden_dim": 16}), loss={"repeats": 2},
                            optim={"ema_decay": 0.9})
    with torch.no_grad():
        for p in fm.ema_net.parameters():
            if torch.count_nonzero(p) == 0:
                p.normal_(0.0, 0.05)
    return save(fm, tmp_path_factory.mktemp("deploy_ckpt") / "fm.ckpt", "fm")


@pytest.fixture(scope="session")
def ppo_ckpt(tmp_path_factory, fm_ckpt):
    """A tiny stage-2 checkpoint whose critic reads 16 points, with non-zero value heads."""
    from rfmpose.training.ppo import PPOModule

    torch.manual_seed(1)
    ppo = PPOModule.from_fm_checkpoint(str(fm_ckpt), critic_hidden_dim=32, critic_points=16)
    with torch.no_grad():
        for p in ppo.net.critic.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return save(ppo, tmp_path_factory.mktemp("deploy_ckpt") / "ppo.ckpt", "ppo")


@pytest.fixture(scope="session")
def scorer_ckpt(tmp_path_factory, fm_ckpt):
    """A tiny ``stage=scorer`` checkpoint whose scorer reads 16 points, with random weights."""
    from rfmpose.training.scorer import ScorerModule

    torch.manual_seed(2)
    module = ScorerModule.from_checkpoint(str(fm_ckpt), network={"name": "frame_pointnet", "num_points": 16,
                                                                 "width": 16, "hidden_dim": 16})
    return save(module, tmp_path_factory.mktemp("deploy_ckpt") / "scorer.ckpt", "scorer")


@pytest.fixture(scope="session")
def models(fm_ckpt, ppo_ckpt, scorer_ckpt):
    """``{"fm": PoseModel, "ppo": PoseModel, "scorer": PoseModel}`` as inference loads them."""
    from rfmpose.inference.checkpoints import load_pose_model

    return {"fm": load_pose_model(fm_ckpt)[0], "ppo": load_pose_model(ppo_ckpt)[0],
            "scorer": load_pose_model(scorer_ckpt)[0]}

