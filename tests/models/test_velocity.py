"""Velocity network: shapes, zero-initialised output, and the split first layer."""

from __future__ import annotations

import pytest
import torch

from rfmpose.models.velocity import GaussianFourierProjection, VelocityNet, head_sizes


def test_shapes_and_zero_init():
    net = VelocityNet(feature_dim=32)
    feat = torch.randn(4, 32)
    v = net(torch.randn(4, 9), torch.rand(4), feat)
    assert v.shape == (4, 9)
    assert torch.count_nonzero(v) == 0  # last layers zero-initialised
    v = net.velocity(torch.randn(4, 7, 9), torch.rand(4, 7), net.condition(feat))
    assert v.shape == (4, 7, 9)


def test_default_size_matches_method():
    # About 1.17 M parameters with a 1024-D feature (+ 1.02 M encoder = the paper's ~2.2 M).
    count = sum(p.numel() for p in VelocityNet().parameters())
    assert 1.1e6 < count < 1.25e6


def test_heads_per_block():
    assert head_sizes(9, 6) == [3, 3, 3]
    assert head_sizes(7, 4) == [4, 3]
    assert head_sizes(6, 3) == [3, 3]
    with pytest.raises(ValueError):
        head_sizes(9, 5)


def _randomise_outputs(net):
    for layer in net.out:
        torch.nn.init.normal_(layer.weight)
        torch.nn.init.normal_(layer.bias)


def test_split_first_layer_equals_concatenated_layer():
    torch.manual_seed(0)
    net = VelocityNet(feature_dim=16, hidden_dim=8, pose_embed_dim=12, time_embed_dim=10)
    _randomise_outputs(net)
    b, k = 3, 5
    feat, x, t = torch.randn(b, 16), torch.randn(b, k, 9), torch.rand(b, k)
    fast = net.velocity(x, t, net.condition(feat))
    # Reference: the concatenation [time, pose, feature] through one Linear per head.
    temb, pemb = net.time_embed(t), net.pose_embed(x)
    cat = torch.cat([temb, pemb, feat[:, None].expand(b, k, 16)], -1)
    w = torch.cat([net.state_proj.weight, net.feature_proj.weight], 1)
    h = torch.relu(cat @ w.t() + net.feature_proj.bias)
    ref = torch.cat([layer(c) for layer, c in zip(net.out, h.split(8, -1))], -1)
    assert torch.allclose(fast, ref, atol=1e-5)
    # Candidates of one object are independent of each other; objects are not mixed.
    one = net.velocity(x[1:2, 2:3], t[1:2, 2:3], net.condition(feat[1:2]))
    assert torch.allclose(one[0, 0], fast[1, 2], atol=1e-5)


def test_depends_on_time_pose_and_feature():
    torch.manual_seed(0)
    net = VelocityNet(feature_dim=16)
    _randomise_outputs(net)
    feat, x, t = torch.randn(2, 16), torch.randn(2, 9), torch.rand(2)
    base = net(x, t, feat)
    assert not torch.allclose(base, net(x, t + 0.1, feat))
    assert not torch.allclose(base, net(x + 0.1, t, feat))
    assert not torch.allclose(base, net(x, t, feat + 0.1))


def test_fourier_features():
    proj = GaussianFourierProjection(128, scale=16.0)
    e = proj(torch.rand(5, 3))
    assert e.shape == (5, 3, 128)
    assert torch.allclose(e[..., :64] ** 2 + e[..., 64:] ** 2, torch.ones(5, 3, 64), atol=1e-5)
