"""Fixtures of the experiments' tests, which run in rfmpose's default ``pytest`` without the
plugin installed: ``experiments/src`` goes on ``sys.path``, and ``one_step_aggregate`` is
registered by hand (for the tests of each module only) unless the installed plugin's entry
point already provides it."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

EXPERIMENTS = Path(__file__).resolve().parents[1]
if str(EXPERIMENTS / "src") not in sys.path:
    sys.path.insert(0, str(EXPERIMENTS / "src"))


@pytest.fixture(scope="module", autouse=True)
def one_step_aggregate_registered():
    """``one_step_aggregate`` in the registry while a module's tests run."""
    from rfmpose import registry
    from rfmpose_experiments.explorations import OneStepAggregateExploration

    if "one_step_aggregate" in registry.names("exploration"):
        yield
        return
    registry.register("exploration", "one_step_aggregate", origin="rfmpose-experiments (source tree)")(
        OneStepAggregateExploration)
    yield
    registry.REGISTRY.unregister("exploration", "one_step_aggregate")


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    """rfmpose's tiny synthetic world without its sequence split (the probes read train and
    test only), generated once per session."""
    from rfmpose.data.synth import generate_world
    from rfmpose.testing.fixtures import TINY_WORLD

    root = tmp_path_factory.mktemp("experiments_world") / "tiny"
    return generate_world(root, seed=0, progress=False, **{**TINY_WORLD, "seq_count": 0})


@pytest.fixture(scope="session")
def tiny_fm(tmp_path_factory):
    """A stage-1 checkpoint of an untrained model with non-zero output heads (so that the policy
    mean depends on x, t and the cloud)."""
    from rfmpose.training.fm import FlowMatchingModule

    torch.manual_seed(0)
    fm = FlowMatchingModule({"encoder": {"name": "pointnet"}}, loss={"repeats": 2}, optim={"ema_decay": 0.9})
    with torch.no_grad():
        for layer in fm.ema_net.velocity.out:
            layer.weight.normal_(0.0, 0.05)
    path = tmp_path_factory.mktemp("experiments_fm") / "fm.ckpt"
    torch.save({"hyper_parameters": dict(fm.hparams), "state_dict": fm.state_dict(),
                "rfmpose": {"stage": "fm", "model": fm.net.spec}}, path)
    return path


@pytest.fixture(scope="session")
def probe():
    """``probe(name)``: the module of ``experiments/probes/<name>.py``."""
    def load(name):
        spec = importlib.util.spec_from_file_location(f"experiments_probe_{name}", EXPERIMENTS / "probes" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
