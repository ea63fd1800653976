"""The box-fit ranker: the cloud mapped into each candidate's frame, scored against the box."""

import pytest
import torch

from rfmpose.errors import UserError
from rfmpose.geometry import rotations as rot
from rfmpose.inference.pipeline import rank_and_aggregate, score_source
from rfmpose.registry import build


def _box_cloud(size, n=400, seed=0):
    """Points on the visible faces (z < 0 half and +y top) of an axis-aligned box."""
    g = torch.Generator().manual_seed(seed)
    p = (torch.rand(n, 3, generator=g) - 0.5) * size
    face = torch.randint(0, 2, (n,), generator=g)
    p[face == 0, 2] = -size[2] / 2
    p[face == 1, 1] = size[1] / 2
    return p


def test_the_true_pose_scores_best_and_is_kept():
    size = torch.tensor([0.2, 0.3, 0.1])
    R = rot.random_rotation(1, generator=torch.Generator().manual_seed(3))[0]
    t = torch.tensor([0.05, -0.1, 0.7])
    points = (_box_cloud(size) @ R.T + t)[None]
    tilt = rot.axis_angle_to_matrix(torch.tensor([[0.5, 0.0, 0.0]]))[0]  # 0.5 rad about x
    candidates_R = torch.stack([R, R @ tilt, R, R @ tilt.T])[None]
    candidates_t = torch.stack([t, t, t + torch.tensor([0.0, 0.08, 0.0]), t])[None]
    ranker = build("ranker", "box_fit")
    rot_scores, trans_scores = ranker.geometric_scores(candidates_R, candidates_t, points, size[None])
    assert rot_scores[0, 0] == pytest.approx(0.0, abs=1e-6)  # every point inside the widened box
    assert (rot_scores[0, 1:] < -1e-3).all()
    keep_rot, keep_trans = ranker(rot_scores, trans_scores, 0.25)
    assert keep_rot.tolist() == [[1.0, 0.0, 0.0, 0.0]] and torch.equal(keep_rot, keep_trans)
    # through the pipeline, the kept candidate is the estimate
    R_est, t_est = rank_and_aggregate(candidates_R, candidates_t, ranker, build("aggregator", "markley"), 0.25,
                                      batch={"points": points}, size=size[None])
    assert torch.allclose(R_est[0], R, atol=1e-4) and torch.allclose(t_est[0], t, atol=1e-6)


def test_the_margin_forgives_a_slightly_small_box():
    size = torch.tensor([0.2, 0.2, 0.2])
    points = _box_cloud(size)[None]
    eye, zero = torch.eye(3)[None, None], torch.zeros(1, 1, 3)
    small = size[None] / 1.1
    strict, _ = build("ranker", "box_fit", margin=0.0).geometric_scores(eye, zero, points, small)
    loose, _ = build("ranker", "box_fit", margin=0.2).geometric_scores(eye, zero, points, small)
    assert strict[0, 0] < -1e-3 and loose[0, 0] == pytest.approx(0.0, abs=1e-7)
    with pytest.raises(ValueError, match="margin must be >= 0"):
        build("ranker", "box_fit", margin=-0.1)


def test_needs_a_size_and_the_points():
    R, t = rot.random_rotation(2, 5), torch.randn(2, 5, 3)
    ranker, agg = build("ranker", "box_fit"), build("aggregator", "markley")
    with pytest.raises(UserError, match="needs the object size.*size head"):
        rank_and_aggregate(R, t, ranker, agg, 0.6, batch={"points": torch.randn(2, 64, 3)})
    with pytest.raises(UserError, match="needs the observed points"):
        rank_and_aggregate(R, t, ranker, agg, 0.6, batch={}, size=torch.ones(2, 3))


def test_estimates_of_a_model_with_a_size_head():
    from rfmpose.models.pose_model import PoseModel
    from rfmpose.testing.contracts import fake_object_batch

    tiny = dict(encoder={"name": "pointnet", "widths": [16, 32]},
                velocity={"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32})
    batch = fake_object_batch(3, 64, seed=0)
    with_size = PoseModel(**tiny, size_head={"name": "mlp", "hidden_dim": 16}).eval()
    out = with_size.estimate(batch, {"num_candidates": 6, "steps": 2, "ranker": "box_fit"})
    assert out["R"].shape == (3, 3, 3)
    assert torch.allclose(torch.linalg.det(out["R"]), torch.ones(3), atol=1e-4)
    without = PoseModel(**tiny, size_head=None).eval()
    with pytest.raises(UserError, match="size head"):
        without.estimate(batch, {"num_candidates": 6, "steps": 2, "ranker": "box_fit"})


def test_auto_ranks_by_the_box_fit_of_a_model_with_a_size_head_and_keeps_all_without():
    """``auto`` (the default) is ``box_fit`` for a stage-1 model with a size head and ``none``
    for one without; with critic values it ranks by them (tests/training/test_ppo.py)."""
    from rfmpose.models.pose_model import PoseModel
    from rfmpose.testing.contracts import fake_object_batch

    tiny = dict(encoder={"name": "pointnet", "widths": [16, 32]},
                velocity={"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32})
    batch = fake_object_batch(3, 64, seed=0)

    def estimate(model, ranker):
        return model.estimate(batch, {"num_candidates": 8, "steps": 2, "ranker": ranker, "aggregator": "markley"}, generator=torch.Generator().manual_seed(0), return_candidates=True)

    torch.manual_seed(0)
    with_size = PoseModel(**tiny, size_head={"name": "mlp", "hidden_dim": 16}).eval()
    auto, box = estimate(with_size, "auto"), estimate(with_size, "box_fit")
    assert torch.equal(auto["candidates_keep_rot"], box["candidates_keep_rot"])
    assert auto["candidates_keep_rot"].sum(1).tolist() == [3.0] * 3  # the default ρ = 0.3 of 8, rounded up
    assert torch.allclose(auto["R"], box["R"]) and torch.equal(auto["candidates_score_rot"], box["candidates_score_rot"])
    assert score_source(build("ranker", "auto"), with_size) == "box_fit"
    without = PoseModel(**tiny, size_head=None).eval()
    auto, keep_all = estimate(without, "auto"), estimate(without, "none")
    assert (auto["candidates_keep_rot"] == 1).all() and torch.allclose(auto["R"], keep_all["R"])
    assert score_source(build("ranker", "auto"), without) is None
