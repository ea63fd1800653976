"""The ``mode`` aggregator answers a bimodal candidate set with one of its modes."""

from __future__ import annotations

import math

import pytest
import torch

from rfmpose.geometry.rotations import axis_angle_to_matrix, random_rotation, rotation_error
from rfmpose.registry import build


def _bimodal(big: int = 30, small: int = 20, spread_deg: float = 4.0, seed: int = 0, apart_deg: float = 180.0):
    """Candidates around a rotation R0 (``big`` of them) and around R0 turned ``apart_deg`` about
    its y axis (``small``): at 180°, a camera seen front or back."""
    g = torch.Generator().manual_seed(seed)
    r0 = random_rotation(1, generator=g)[0]
    flip = r0 @ axis_angle_to_matrix(torch.tensor([0.0, math.radians(apart_deg), 0.0]))
    jitter = axis_angle_to_matrix(torch.randn(big + small, 3, generator=g) * math.radians(spread_deg) / math.sqrt(3))
    centres = torch.stack([r0] * big + [flip] * small)
    return r0, flip, (centres @ jitter)[None]


def _deg(a, b):
    return float(torch.rad2deg(rotation_error(a[None], b[None], False))[0])


@pytest.mark.parametrize("apart_deg, average", [(90.0, "mean"), (90.0, "markley"), (120.0, "markley")])
def test_a_bimodal_set_is_answered_by_its_larger_mode(apart_deg, average):
    """Where an average of both modes is a pose in neither (modes less than half a turn apart),
    the mode aggregator answers with the larger mode."""
    r0, flip, rotations = _bimodal(apart_deg=apart_deg)
    t = torch.zeros(1, rotations.shape[1], 3)
    mode_R, _ = build("aggregator", "mode")(rotations, t)
    other_R, _ = build("aggregator", average)(rotations, t)
    assert _deg(mode_R[0], r0) < 3.0
    assert _deg(other_R[0], r0) > 10.0 and _deg(other_R[0], flip) > 10.0


def test_modes_half_a_turn_apart():
    """Half a turn apart (a camera seen front or back), Markley's and the chordal mean already
    pick the larger mode (orthogonal quaternions; the other mode's matrices cancel), and so does
    the mode aggregator."""
    r0, _, rotations = _bimodal(apart_deg=180.0)
    t = torch.zeros(1, rotations.shape[1], 3)
    for name in ("mode", "markley", "mean"):
        assert _deg(build("aggregator", name)(rotations, t)[0][0], r0) < 3.0, name


def test_only_kept_candidates_count_and_the_mode_sets_the_translation():
    r0, flip, rotations = _bimodal(big=30, small=20)
    t = torch.cat([torch.zeros(1, 30, 3), torch.ones(1, 20, 3)], 1)
    keep = torch.cat([torch.zeros(1, 25), torch.ones(1, 25)], 1)  # 5 near r0, 20 near flip kept
    R, trans = build("aggregator", "mode")(rotations, t, keep, keep)
    assert _deg(R[0], flip) < 3.0
    assert torch.allclose(trans, torch.ones(1, 3))  # the mode's translations, not the others'


def test_one_mode_gives_about_what_markley_gives():
    _, _, rotations = _bimodal(big=40, small=0, spread_deg=8.0)
    t = torch.randn(1, 40, 3)
    mode_R, mode_t = build("aggregator", "mode", bandwidth_deg=60.0)(rotations, t)
    markley_R, markley_t = build("aggregator", "markley")(rotations, t)
    assert _deg(mode_R[0], markley_R[0]) < 0.5 and torch.allclose(mode_t, markley_t, atol=1e-5)


def test_bandwidth_is_checked():
    with pytest.raises(ValueError, match="bandwidth_deg"):
        build("aggregator", "mode", bandwidth_deg=0.0)
