"""Test settings of the model tests."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _single_thread():
    """Small test models run faster on one intra-op thread, and on a shared, oversubscribed CPU
    two threads make every small op wait for a descheduled peer."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
