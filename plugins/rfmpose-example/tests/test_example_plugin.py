"""The plugin's own tests: rfmpose's contract checks (from its pytest plugin) and a unit test."""

import torch

from rfmpose.geometry import rotations as rot


def test_encoder_contract(rfmpose_contract):
    rfmpose_contract("encoder", "mini_pointnet")


def test_aggregator_contract(rfmpose_contract):
    rfmpose_contract("aggregator", "trimmed_markley", trim=0.25)


def test_trimming_ignores_an_outlier():
    from rfmpose_example.aggregators import TrimmedMarkley

    centre = torch.eye(3)
    near = rot.axis_angle_to_matrix(0.01 * torch.randn(9, 3, generator=torch.Generator().manual_seed(0)))
    far = rot.axis_angle_to_matrix(torch.tensor([[0.0, 2.5, 0.0]]))
    cands = torch.cat([near, far])[None]
    R, _ = TrimmedMarkley(trim=0.1)(cands, torch.zeros(1, 10, 3))
    assert torch.rad2deg(rot.geodesic_angle(R, centre[None])).item() < 1.0


def test_recipe_contract(rfmpose_contract):
    rfmpose_contract("recipe", "fm_head")


def test_the_recipe_keeps_the_encoder_fixed():
    from rfmpose.cli import compose_config
    from rfmpose_example.recipes import FrozenEncoderFlow

    module = FrozenEncoderFlow.from_config(compose_config("fit", ["stage=fm_head", "debug=fast"]))
    assert not any(p.requires_grad for p in module.net.encoder.parameters())
    assert all(p.requires_grad for p in module.net.velocity.parameters())
