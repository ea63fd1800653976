"""Session fixtures of the API and CLI tests: tiny FM and PPO checkpoints."""

from __future__ import annotations

import pytest

from api_helpers import save_module, tiny_fm


@pytest.fixture(scope="session")
def fm_ckpt(tmp_path_factory):
    return save_module(tiny_fm(), tmp_path_factory.mktemp("ckpt") / "fm.ckpt", "fm")


@pytest.fixture(scope="session")
def ppo_ckpt(tmp_path_factory, fm_ckpt):
    from rfmpose.training.ppo import PPOModule

    ppo = PPOModule.from_fm_checkpoint(str(fm_ckpt), critic_hidden_dim=32)
    return save_module(ppo, tmp_path_factory.mktemp("ckpt") / "ppo.ckpt", "ppo")


