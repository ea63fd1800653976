"""Encoders: shapes, permutation and translation invariance, gradient flow, device-agnostic
code, and the exactness of the fast PointNet++ rewrites."""

from __future__ import annotations

import inspect

import pytest
import torch

from rfmpose import registry
from rfmpose.models import encoders as enc
from rfmpose.models.encoders import DGCNNEncoder, EdgeConv, PCNEncoder, PointNet, PointNet2MSG

# A small PointNet++ of the same structure, to keep the tests fast.
SMALL = dict(
    num_centres=(32, 16, None),
    radii=((0.03, 0.06), (0.06, 0.12), None),
    nsamples=((4, 8), (4, 8), None),
    mlps=(((8, 16), (8, 16)), ((16, 32), (16, 32)), ((32, 64), (32, 64))),
)


def _cloud(b=3, n=128, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(b, n, 3, generator=g) - 0.5) * 0.2 + torch.tensor([0.1, -0.05, 0.7])


@pytest.mark.parametrize("name", ["pointnet", "pointnet2", "pcn", "dgcnn"])
def test_registered_default_shapes(name):
    model = registry.build("encoder", name).eval()
    assert model.feature_dim == 1024
    with torch.no_grad():
        out = model(_cloud(2, 1024))
    assert out.shape == (2, 1024)
    assert torch.isfinite(out).all()


def test_pointnet2_light_parameter_count():
    # GenPose's light MSG setting: about 1.02 M parameters.
    count = sum(p.numel() for p in PointNet2MSG().parameters())
    assert 1.0e6 < count < 1.05e6


SMALL_MAKERS = [
    lambda: PointNet(),
    lambda: PointNet2MSG(**SMALL),
    lambda: PCNEncoder(first=(16, 32), second=(32, 64)),
    lambda: DGCNNEncoder(k=8, edge_widths=((16, 16), (16,)), widths=(64,)),
]


@pytest.mark.parametrize("make", SMALL_MAKERS)
def test_permutation_and_translation_invariance(make):
    torch.manual_seed(0)
    model = make().eval()
    x = _cloud()
    perm = torch.randperm(x.shape[1])
    with torch.no_grad():
        a = model(x)
        b = model(x[:, perm])
        c = model(x + torch.tensor([0.3, -0.2, 0.5]))
    assert torch.allclose(a, b, atol=1e-5)
    assert torch.allclose(a, c, atol=1e-4)
    # and the feature does depend on the cloud
    with torch.no_grad():
        d = model(x * 1.5)
    assert not torch.allclose(a, d, atol=1e-3)


@pytest.mark.parametrize("make", SMALL_MAKERS)
def test_gradient_reaches_every_parameter(make):
    torch.manual_seed(0)
    model = make()
    out = model(_cloud())
    (out * torch.randn_like(out)).sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_chunking_does_not_change_the_result():
    torch.manual_seed(0)
    model = PointNet2MSG(**SMALL).eval()
    x = _cloud(b=5)
    with torch.no_grad():
        whole = model(x)
        model.chunk_size = 2
        chunked = model(x)
    assert torch.allclose(whole, chunked, atol=1e-6)


def _naive_level(level, xyz, features):
    """The textbook computation: gather [(p - c)/r, f] per neighbour, MLP, max."""
    b = xyz.shape[0]
    dist = ((xyz[:, :, None] - xyz[:, None]) ** 2).sum(-1)
    centre_idx = enc.farthest_point_sample(xyz, level.num_centres)
    centres = xyz[torch.arange(b)[:, None], centre_idx]
    d_c = ((centres[:, :, None] - xyz[:, None]) ** 2).sum(-1)
    outs = []
    for mlp, r, k in zip(level.mlps, level.radii, level.nsamples):
        order = d_c.argsort(-1)[..., :k]
        inside = d_c.gather(-1, order) <= r * r
        idx = torch.where(inside, order, order[..., :1])
        nb = xyz[torch.arange(b)[:, None, None], idx]
        rel = (nb - centres[:, :, None]) / r
        h = rel if features is None else torch.cat([rel, features[torch.arange(b)[:, None, None], idx]], -1)
        h = torch.relu(mlp.first(h))
        for layer in mlp.rest:
            h = torch.relu(layer(h))
        outs.append(h.amax(-2))
    del dist
    return centres, torch.cat(outs, -1)


def test_fast_set_abstraction_matches_textbook_computation():
    torch.manual_seed(0)
    model = PointNet2MSG(**SMALL).eval()
    x = _cloud(b=2)
    xyz = x - x.mean(1, keepdim=True)
    with torch.no_grad():
        c_fast, f_fast = model.levels[0](xyz, None)
        c_ref, f_ref = _naive_level(model.levels[0], xyz, None)
        assert torch.allclose(c_fast, c_ref)
        assert torch.allclose(f_fast, f_ref, atol=1e-5)
        c2_fast, f2_fast = model.levels[1](c_fast, f_fast)
        c2_ref, f2_ref = _naive_level(model.levels[1], c_ref, f_ref)
        assert torch.allclose(f2_fast, f2_ref, atol=1e-5)


def test_farthest_point_sample_spreads_points():
    # On a line of points, FPS from the far end picks both ends first, then the middle.
    line = torch.linspace(-1, 1, 21)[None, :, None] * torch.tensor([1.0, 0.0, 0.0])
    idx = enc.farthest_point_sample(line, 3)
    assert set(idx[0, :2].tolist()) == {0, 20}
    assert idx[0, 2].item() == 10
    assert len(set(enc.farthest_point_sample(_cloud(1, 64), 64)[0].tolist())) == 64


def test_ball_query_pads_with_nearest():
    xyz = torch.tensor([[[0.0, 0, 0], [0.01, 0, 0], [0.5, 0, 0], [0.9, 0, 0]]])
    d = torch.cdist(xyz[:, :1], xyz)
    nearest = d.topk(3, largest=False).indices
    idx = enc.ball_query(d, 0.05, nearest, 3)
    assert idx.tolist() == [[[0, 1, 0]]]


def test_code_path_has_no_device_branches():
    src = inspect.getsource(enc)
    for token in ("cuda", ".device.type", "is_cuda", "torch.backends"):
        assert token not in src, token


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.gpu
def test_cuda_matches_cpu():
    torch.manual_seed(0)
    model = PointNet2MSG(**SMALL).eval()
    x = _cloud()
    with torch.no_grad():
        cpu = model(x)
        gpu = model.cuda()(x.cuda()).cpu()
    assert torch.allclose(cpu, gpu, atol=1e-4)


def test_bad_input_shape():
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        PointNet()(torch.zeros(4, 3))


def test_pointnet2_accepts_clouds_smaller_than_its_centre_count():
    model = PointNet2MSG().eval()
    with torch.no_grad():
        out = model(_cloud(2, 256))
    assert out.shape == (2, 1024) and torch.isfinite(out).all()


def test_edge_conv_matches_textbook_computation():
    """The per-point first layer equals the MLP applied to every [x_i, x_j - x_i] pair."""
    torch.manual_seed(0)
    layer = EdgeConv(3, (8, 16)).eval()
    x = _cloud(2, 40)
    idx = enc.knn(x, 5)
    with torch.no_grad():
        fast = layer(x, idx)
        xi = x[:, :, None].expand(-1, -1, 5, -1)
        xj = enc.gather_points(x, idx)
        w = torch.cat([layer.centre.weight, layer.neighbour.weight], dim=1)  # acts on [x_i, x_j - x_i]
        pre = torch.cat([xi, xj - xi], dim=-1) @ w.t() + layer.centre.bias
        slow = layer.rest(torch.relu(layer.norm(pre))).max(dim=2).values
    assert torch.allclose(fast, slow, atol=1e-5)


def test_knn_includes_the_point_itself_first():
    x = _cloud(1, 30)
    idx = enc.knn(x, 4)
    assert torch.equal(idx[0, :, 0], torch.arange(30))


@pytest.mark.parametrize("make", [lambda: PointNet(), lambda: PCNEncoder(first=(16, 32), second=(32,)),
                                  lambda: PCNEncoder(first=(16, 32), second=(32, 64)),
                                  lambda: PCNEncoder(first=(8,), second=(16, 24, 64))])
def test_fused_encoders_equal_their_encoders(make):
    """The inference rearrangements of the fused and onnx backends compute the same features."""
    from rfmpose.models.networks import FusedPCN, FusedPointNet, fused_encoder

    torch.manual_seed(0)
    model = make().eval()
    for p in model.parameters():  # non-trivial biases and norms
        p.data.add_(torch.randn_like(p) * 0.1)
    fused = fused_encoder(type("M", (), {"encoder": model})())
    assert isinstance(fused, (FusedPCN, FusedPointNet))
    x = _cloud(4, 96)
    with torch.no_grad():
        torch.testing.assert_close(fused(x), model(x), atol=2e-5, rtol=1e-5)
