"""Refinement passes: settings and their one-line errors, and what ``PoseModel.estimate`` does
with them (a pass is a warm start of the flow from the estimate; off is the single pass)."""

from __future__ import annotations

import pytest
import torch

from rfmpose.errors import UserError
from rfmpose.inference.refinement import Refinement

DEFAULT_REFINE = Refinement()
from rfmpose.models.networks import TorchNetworks
from rfmpose.models.pose_model import PoseModel

SPEC = {"encoder": {"name": "pointnet", "widths": [16, 32, 64]},
        "velocity": {"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32}}


def _model():
    torch.manual_seed(0)
    model = PoseModel(**SPEC).eval()
    with torch.no_grad():
        for p in model.parameters():  # non-zero heads: the poses depend on the networks
            p.add_(torch.randn_like(p) * 0.05)
    return model


def _points(b=2):
    g = torch.Generator().manual_seed(3)
    return torch.randn(b, 96, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.1, 0.8])


@pytest.mark.parametrize(("value", "expected"), [
    (None, Refinement(passes=0)), (False, Refinement(passes=0)), (0, Refinement(passes=0)), (2, Refinement(passes=2)),
    ({"start": 0.8}, Refinement(start=0.8)), (DEFAULT_REFINE, DEFAULT_REFINE),
    ({"passes": 1, "start": 0.9, "steps": 2}, DEFAULT_REFINE),
])
def test_config_values(value, expected):
    assert Refinement.of(value) == expected


@pytest.mark.parametrize(("value", "match"), [
    ({"passes": -1}, r"sampling.refine.passes=-1; expected an integer >= 0"),
    ({"start": 1.0}, r"sampling.refine.start=1.0; expected a number in \(0, 1\)"),
    ({"start": 0}, r"sampling.refine.start=0; expected a number in \(0, 1\)"),
    ({"steps": 0}, r"sampling.refine.steps=0; expected an integer >= 1"),
    ({"steps": 1.5}, r"sampling.refine.steps=1.5; expected an integer >= 1"),
    ({"pases": 1}, r"sampling.refine: unknown key 'pases'"),
    ("twice", r"sampling.refine='twice'; expected a mapping"),
])
def test_bad_values_are_one_line_errors(value, match):
    with pytest.raises(UserError, match=match) as info:
        Refinement.of(value)
    assert "\n" not in str(info.value)


def test_sampling_section_absent_is_the_default_and_null_is_off():
    from rfmpose.inference.settings import from_config

    assert from_config({}).refine == DEFAULT_REFINE
    assert from_config({"sampling": {"refine": None}}).refine.passes == 0

def test_off_is_the_single_pass_and_a_pass_restarts_from_the_estimate():
    """refine=0 is the first pass alone; one pass is the flow warm-started from that estimate with
    the next prior draws of the generator, then ranked and aggregated the same way."""
    model, points = _model(), _points()
    first = model.estimate({"points": points}, {"num_candidates": 8, "steps": 4, "ranker": "none", "aggregator": "mean", "refine": 0, "cloud_filter": "none"}, generator=torch.Generator().manual_seed(1), return_candidates=True)
    g = torch.Generator().manual_seed(1)
    assert torch.equal(first["candidates_R"], model.sample(points, 8, 4, generator=g)["R"])
    refined = model.estimate({"points": points}, {"num_candidates": 8, "steps": 4, "ranker": "none", "aggregator": "mean", "refine": {"start": 0.8}, "cloud_filter": "none"}, generator=torch.Generator().manual_seed(1), return_candidates=True)
    x = model.encode_pose(first["R"], first["t"], points)
    warm = model.sample(points, 8, 2, x_init=x, t0=0.8, generator=g)  # g continues after the first pass
    assert torch.allclose(refined["candidates_R"], warm["R"], atol=1e-6)
    assert torch.allclose(refined["candidates_t"], warm["t"], atol=1e-6)
    assert not torch.allclose(refined["R"], first["R"])


def test_passes_encode_the_clouds_once():
    model, points = _model(), _points()
    nets = TorchNetworks(model)
    calls = []
    encode = nets.encode
    nets.encode = lambda p: calls.append(p.shape) or encode(p)
    model.estimate({"points": points}, {"num_candidates": 6, "steps": 3, "ranker": "none", "refine": 2}, networks=nets)
    assert len(calls) == 1
