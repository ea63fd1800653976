"""The candidate scorer's geometry and loss: what it reads of a candidate does not depend on the
camera frame, and the listwise loss is smallest when the scores order the candidates by error."""

from __future__ import annotations

import torch

from rfmpose.geometry.rotations import random_rotation
from rfmpose.models.scorer import FramePointNetScorer, candidate_frames, even_stride, listwise_loss


def _scene(seed=0, b=2, k=5, n=40):
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(b, n, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 0.8])
    rotations = random_rotation(b * k, generator=g).view(b, k, 3, 3)
    translations = points.mean(1, keepdim=True) + 0.01 * torch.randn(b, k, 3, generator=g)
    size = torch.rand(b, 3, generator=g) * 0.1 + 0.05
    return points, rotations, translations, size


def test_the_true_pose_maps_the_points_into_the_object_frame():
    points, rotations, translations, size = _scene()
    local, half = candidate_frames(points, rotations, translations, size, 8)
    p = even_stride(points, 8)
    back = torch.einsum("bkij,bknj->bkni", rotations, local) + translations[:, :, None]
    assert torch.allclose(back, p[:, None].expand_as(back), atol=1e-6)
    assert torch.allclose(half, 0.5 * size[:, None].expand_as(half))


def test_a_camera_motion_leaves_the_candidate_frames_unchanged():
    points, rotations, translations, size = _scene(1)
    q = random_rotation(1, generator=torch.Generator().manual_seed(7))[0]
    shift = torch.tensor([0.1, -0.2, 0.3])
    moved = candidate_frames(points @ q.T + shift, q @ rotations, translations @ q.T + shift, size, 16)[0]
    local = candidate_frames(points, rotations, translations, size, 16)[0]
    assert torch.allclose(moved, local, atol=1e-5)
    scorer = FramePointNetScorer(num_points=16, width=8, hidden_dim=16)
    half = (0.5 * size)[:, None].expand(-1, 5, -1).flatten(0, 1)
    assert torch.allclose(scorer(moved.flatten(0, 1), half), scorer(local.flatten(0, 1), half), atol=1e-4)


def test_listwise_loss_is_smallest_for_the_target_order_and_ignores_offsets():
    g = torch.Generator().manual_seed(0)
    errors = torch.rand(4, 10, generator=g) * 20
    target = -errors / 5.0
    best = listwise_loss(target, errors, 5.0)
    assert torch.allclose(listwise_loss(target + 3.0, errors, 5.0), best)
    for seed in range(5):
        other = torch.randn(4, 10, generator=torch.Generator().manual_seed(seed))
        assert listwise_loss(other, errors, 5.0) > best
    assert listwise_loss(errors / 5.0, errors, 5.0) > listwise_loss(torch.zeros_like(errors), errors, 5.0)
