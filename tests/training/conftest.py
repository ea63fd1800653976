"""Registers the fake data module of :mod:`fakes` as datamodule ``fake`` for these tests."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from rfmpose import registry


def _load_fakes():
    name = "rfmpose_tests_training_fakes"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("fakes.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


fakes = _load_fakes()
registry.register("datamodule", "fake", origin="tests/training/fakes.py")(fakes.FakeDataModule)


@pytest.fixture
def fake_dm():
    """A tiny fake data module: 3 objects, 64 points, batches of 4."""
    return fakes.FakeDataModule(num_points=64, batch_size=4, train_size=16, val_size=8)


@pytest.fixture(autouse=True)
def _single_thread():
    """These models are tiny: one intra-op thread is faster, and on a shared, oversubscribed
    CPU two threads make every small op wait for a descheduled peer (10-100x slower)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
