"""Every registered pose parameterisation round-trips and decodes any vector to a rotation."""

import pytest
import torch

from rfmpose.geometry.rotations import random_rotation
from rfmpose.registry import build, names


@pytest.mark.parametrize("name", names("pose"))
def test_round_trip(name):
    pose = build("pose", name)
    R = random_rotation(16, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    t = torch.randn(16, 3, dtype=torch.float64)
    c = t + 0.05 * torch.randn(16, 3, dtype=torch.float64)
    x = pose.encode(R, t, c)
    assert x.shape == (16, pose.dim)
    R2, t2 = pose.decode(x, c)
    assert torch.allclose(R2, R, atol=1e-8) and torch.allclose(t2, t, atol=1e-12)


@pytest.mark.parametrize("name", names("pose"))
def test_decode_any_vector_gives_rotation(name):
    pose = build("pose", name)
    x = torch.randn(32, pose.dim)
    R, t = pose.decode(x, torch.zeros(32, 3))
    assert torch.allclose(torch.linalg.det(R), torch.ones(32), atol=1e-4)
    assert t.shape == (32, 3)


def test_rot6d_is_default_nine_dimensional():
    pose = build("pose", {"name": "rot6d", "translation_scale": 0.1})
    assert pose.dim == 9
    x = pose.encode(torch.eye(3)[None], torch.tensor([[0.1, 0.0, 0.5]]), torch.tensor([[0.0, 0.0, 0.5]]))
    assert torch.allclose(x, torch.tensor([[1.0, 0, 0, 0, 1, 0, 1, 0, 0]]))


def test_bad_translation_scale():
    with pytest.raises(ValueError, match="translation_scale"):
        build("pose", {"name": "rot6d", "translation_scale": 0})
