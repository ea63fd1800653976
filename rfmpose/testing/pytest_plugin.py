"""pytest plugin (entry point ``pytest11``) with fixtures for rfmpose plugin authors."""

from __future__ import annotations

import pytest


@pytest.fixture
def rfmpose_contract():
    """The contract checker: ``rfmpose_contract(kind, name, **kwargs)`` builds and checks."""
    from rfmpose.testing.contracts import check_component

    return check_component


@pytest.fixture
def fake_object_batch():
    """Factory of fake object-sample batches: ``fake_object_batch(batch_size, num_points)``."""
    from rfmpose.testing.contracts import fake_object_batch as make

    return make
