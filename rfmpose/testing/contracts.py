"""Contract checks every registered component must pass, built-in or plugin.

Plugin authors call them from their own tests (the ``rfmpose_contract`` pytest fixture gives
:func:`check_component`)::

    def test_my_encoder(rfmpose_contract):
        rfmpose_contract("encoder", "my_encoder")

Each check builds the component from its name (with optional keyword arguments), exercises
the interface of its kind with small random inputs and raises ``AssertionError`` with a
message saying which promise was broken.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from rfmpose import registry
from rfmpose.categories import CATEGORIES
from rfmpose.geometry import rotations as rot


def fake_object_batch(batch_size: int = 4, num_points: int = 128, seed: int = 0) -> dict[str, Any]:
    """A batch of object samples (the data contract) with points on random boxes."""
    g = torch.Generator().manual_seed(seed)
    R = rot.random_rotation(batch_size, generator=g)
    t = torch.tensor([0.0, 0.0, 0.7]) + 0.1 * torch.randn(batch_size, 3, generator=g)
    size = 0.05 + 0.2 * torch.rand(batch_size, 3, generator=g)
    local = (torch.rand(batch_size, num_points, 3, generator=g) - 0.5) * size[:, None]
    points = local @ R.transpose(1, 2) + t[:, None]
    return {
        "points": points,
        "R": R,
        "t": t,
        "size": size,
        "scale": size.norm(dim=-1),
        "category": torch.arange(batch_size) % len(CATEGORIES),
        "handle_visible": torch.ones(batch_size, dtype=torch.bool),
        "frame_id": [f"fake/{i:04d}" for i in range(batch_size)],
        "instance_id": torch.arange(batch_size) + 1,
        "score": torch.ones(batch_size),
    }


def check_pose(obj: Any) -> None:
    """Encode/decode round trip; any vector decodes to a proper rotation."""
    R = rot.random_rotation(8, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    t = torch.randn(8, 3, dtype=torch.float64)
    x = obj.encode(R, t, torch.zeros(8, 3, dtype=torch.float64))
    assert x.shape == (8, obj.dim), f"encode gave {tuple(x.shape)}, expected (8, {obj.dim})"
    R2, t2 = obj.decode(x, torch.zeros(8, 3, dtype=torch.float64))
    assert torch.allclose(R2, R, atol=1e-6), "decode(encode(R)) != R"
    assert torch.allclose(t2, t, atol=1e-9), "decode(encode(t)) != t"
    R3, _ = obj.decode(torch.randn(8, obj.dim, dtype=torch.float64), torch.zeros(8, 3, dtype=torch.float64))
    det = torch.linalg.det(R3)
    assert torch.allclose(det, torch.ones_like(det), atol=1e-6), "decode of a random vector is no rotation"


def check_integrator(obj: Any) -> None:
    """Exact on a constant field; keeps shapes; the path has H + 1 states."""
    x0 = torch.randn(5, 3, 9, dtype=torch.float64)
    v = torch.randn(9, dtype=torch.float64)
    x1 = obj(lambda x, t: v.expand_as(x), x0, 0.0, 1.0, steps=4)
    assert x1.shape == x0.shape, "integration changed the shape"
    assert torch.allclose(x1, x0 + v), "not exact on a constant velocity field"
    path = obj(lambda x, t: v.expand_as(x), x0, 0.3, 1.0, steps=7, return_path=True)
    assert path.shape == (8, *x0.shape), f"path shape {tuple(path.shape)}, expected (8, ...)"
    assert torch.allclose(path[-1], x0 + 0.7 * v), "partial interval [t0, 1] integrated wrongly"


def check_ranker(obj: Any) -> None:
    """Masks of shape (B, K), values in {0, 1}, ceil(ρK) ones per row."""
    from rfmpose.inference.rankers import keep_count

    scores = torch.randn(3, 10)
    for ratio in (0.2, 0.6, 1.0):
        rk, tk = obj(scores, -scores, ratio, num_candidates=10)
        for mask in (rk, tk):
            assert mask.shape == (3, 10), f"mask shape {tuple(mask.shape)}"
            assert set(mask.unique().tolist()) <= {0.0, 1.0}, "mask values outside {0, 1}"
            counts = mask.sum(-1)
            expected = 10 if type(obj).__name__ == "KeepAllRanker" else keep_count(10, ratio)
            assert (counts == expected).all(), f"kept {counts.tolist()} at ρ={ratio}, expected {expected}"


def check_aggregator(obj: Any) -> None:
    """Identical candidates aggregate to themselves; outputs are rotations of shape (B, 3, 3)."""
    R = rot.random_rotation(4, generator=torch.Generator().manual_seed(1))
    t = torch.randn(4, 3)
    Rk, tk = R[:, None].expand(4, 6, 3, 3), t[:, None].expand(4, 6, 3)
    Ra, ta = obj(Rk, tk, None, None)
    assert Ra.shape == (4, 3, 3) and ta.shape == (4, 3), "wrong output shapes"
    assert torch.allclose(Ra, R, atol=1e-4), "identical rotations did not aggregate to themselves"
    assert torch.allclose(ta, t, atol=1e-5), "identical translations did not aggregate to themselves"
    Rr = rot.random_rotation(4, 6, generator=torch.Generator().manual_seed(2))
    Ra, _ = obj(Rr, torch.randn(4, 6, 3), torch.rand(4, 6), torch.rand(4, 6))
    det = torch.linalg.det(Ra)
    assert torch.allclose(det, torch.ones_like(det), atol=1e-4), "aggregate is not a rotation"


def check_encoder(obj: Any) -> None:
    """(B, N, 3) → (B, feature_dim), finite, permutation invariant, gradients reach the weights."""
    obj.eval()
    dim = getattr(obj, "feature_dim", None)
    assert isinstance(dim, int) and dim > 0, "encoder needs an int attribute feature_dim"
    pts = fake_object_batch(2, 1024)["points"]
    with torch.no_grad():
        f = obj(pts)
        perm = torch.randperm(1024, generator=torch.Generator().manual_seed(0))
        f_perm = obj(pts[:, perm])
    assert f.shape == (2, dim), f"feature shape {tuple(f.shape)}, expected (2, {dim})"
    assert torch.isfinite(f).all(), "non-finite features"
    scale = f.abs().max().clamp_min(1e-6)
    assert ((f - f_perm).abs().max() / scale) < 0.2, "features change a lot under point permutation"
    obj.train()
    params = [p for p in obj.parameters() if p.requires_grad]
    if params:
        obj(pts).square().mean().backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in params), "no gradient"
        obj.zero_grad(set_to_none=True)


def check_estimator(obj: Any) -> None:
    """``estimate_samples(batch)`` gives rotations (B, 3, 3) and translations (B, 3)."""
    batch = fake_object_batch(3, 128)
    out = obj.estimate_samples(batch)
    assert out["R"].shape == (3, 3, 3) and out["t"].shape == (3, 3), "wrong estimate shapes"
    det = torch.linalg.det(out["R"].double())
    assert torch.allclose(det, torch.ones_like(det), atol=1e-4), "estimated R is not a rotation"


def check_datamodule(obj: Any) -> None:
    """A LightningDataModule."""
    import lightning as L

    assert isinstance(obj, L.LightningDataModule), f"{type(obj).__name__} is no LightningDataModule"


def check_size_head(obj: Any) -> None:
    """Feature ``(B, feature_dim)`` → positive finite sizes ``(B, 3)``; a scalar loss that trains."""
    dim = getattr(obj, "feature_dim", None)
    assert isinstance(dim, int) and dim > 0, "size head needs an int attribute feature_dim"
    g = torch.Generator().manual_seed(0)
    feature = torch.randn(4, dim, generator=g)
    size = fake_object_batch(4)["size"]
    with torch.no_grad():
        pred = obj(feature)
    assert pred.shape == (4, 3), f"size shape {tuple(pred.shape)}, expected (4, 3)"
    assert torch.isfinite(pred).all() and (pred > 0).all(), "sizes must be finite and positive"
    loss = obj.loss(feature, size)
    assert loss.dim() == 0 and torch.isfinite(loss), "loss must be a finite scalar"
    params = [p for p in obj.parameters() if p.requires_grad]
    if params:
        opt = torch.optim.Adam(params, lr=1e-2)
        for _ in range(50):
            opt.zero_grad()
            obj.loss(feature, size).backward()
            opt.step()
        with torch.no_grad():
            final = float(obj.loss(feature, size))
        assert final < float(loss.detach()), "the loss does not decrease when fitting 4 samples"


def check_exploration(obj: Any) -> None:
    """``rollout(model, batch, settings, generator)`` of a tiny model with a critic on a fake batch:
    a :class:`~rfmpose.training.ppo.exploration.Rollout` whose actor transitions and critic states
    have consistent shapes, are finite, drawn without gradients, and index the batch's objects;
    the same generator seed gives the same rollout."""
    from rfmpose.models.pose_model import PoseModel
    from rfmpose.training.settings import PPOSettings

    assert isinstance(getattr(obj, "advantages_read_critic", None), bool), \
        "an exploration strategy needs a bool attribute advantages_read_critic"
    torch.manual_seed(0)
    model = PoseModel(encoder={"name": "pointnet"}, critic={"hidden_dim": 32, "num_points": 8})
    settings = PPOSettings(rollout_steps=3, rollouts_per_object=2, groups_per_object=2)
    b, d, f = 3, model.pose.dim, model.encoder.feature_dim
    batch = fake_object_batch(b, 64)
    out = obj.rollout(model, batch, settings, generator=torch.Generator().manual_seed(0))
    for field in ("actor", "critic", "old_values", "feature", "stats"):
        assert hasattr(out, field), f"the rollout has no {field!r} (expected a Rollout)"

    def check_part(part: str, data: Any, shapes: dict[str, tuple[int, ...]]) -> int:
        assert isinstance(data, dict), f"rollout.{part} must be a dict of tensors"
        missing = sorted((set(shapes) | {"obj"}) - set(data))
        assert not missing, f"rollout.{part} lacks {', '.join(missing)}"
        obj_index = data["obj"]
        assert isinstance(obj_index, torch.Tensor) and obj_index.dim() == 1 and len(obj_index) > 0, \
            f"rollout.{part}['obj'] must be a non-empty (M,) tensor"
        assert not obj_index.is_floating_point() and obj_index.dtype != torch.bool, \
            f"rollout.{part}['obj'] must hold integer object indices, got {obj_index.dtype}"
        assert int(obj_index.min()) >= 0 and int(obj_index.max()) < b, \
            f"rollout.{part}['obj'] must index the batch's {b} objects, got values in " \
            f"[{int(obj_index.min())}, {int(obj_index.max())}]"
        m = len(obj_index)
        for key, tail in shapes.items():
            value = data[key]
            assert isinstance(value, torch.Tensor), f"rollout.{part}[{key!r}] is not a tensor"
            assert tuple(value.shape) == (m, *tail), \
                f"rollout.{part}[{key!r}] has shape {tuple(value.shape)}, expected {(m, *tail)}"
            assert torch.isfinite(value).all(), f"rollout.{part}[{key!r}] is not finite"
            assert not value.requires_grad, f"rollout.{part}[{key!r}] carries gradients (draw rollouts under no_grad)"
        return m

    check_part("actor", out.actor, {"x": (d,), "t": (), "a": (d,), "logp": (), "adv": ()})
    m = check_part("critic", out.critic, {"x": (d,), "t": (), "target": (2,)})
    assert isinstance(out.old_values, torch.Tensor) and tuple(out.old_values.shape) == (m, 2), \
        f"rollout.old_values must be ({m}, 2), one [V_rot, V_trans] per critic state"
    assert torch.isfinite(out.old_values).all(), "rollout.old_values is not finite"
    assert isinstance(out.feature, torch.Tensor) and tuple(out.feature.shape) == (b, f), \
        f"rollout.feature has shape {tuple(getattr(out.feature, 'shape', ()))}, expected {(b, f)}"
    assert torch.isfinite(out.feature).all(), "rollout.feature is not finite"
    assert isinstance(out.stats, dict), "rollout.stats must be a dict of numbers"
    for key, value in out.stats.items():
        assert isinstance(value, (int, float)) and value == value, f"rollout.stats[{key!r}] is not a number"
    again = obj.rollout(model, batch, settings, generator=torch.Generator().manual_seed(0))
    for key, value in out.actor.items():
        assert torch.equal(value, again.actor[key]), f"rollout.actor[{key!r}] differs with the same generator seed"


def tiny_window(seed: int = 0) -> Any:
    """A rendered-like :class:`~rfmpose.data.windows.Window`: a 24 × 24 px disc of the instance
    at 0.5 m in front of a table at 0.6 m, a neighbour instance at the side, a wall beyond."""
    from rfmpose.data.camera import REAL_INTRINSICS
    from rfmpose.data.windows import OTHER, THIS, Window

    v, u = np.indices((64, 64))
    depth = np.full((64, 64), 600, np.uint16)
    depth[:, 56:] = 2500  # wall
    labels = np.zeros((64, 64), np.uint8)
    disc = (v - 32) ** 2 + (u - 28) ** 2 <= 12 ** 2
    labels[disc], depth[disc] = THIS, 500
    side = (v > 40) & (u < 10)
    labels[side], depth[side] = OTHER, 550
    return Window(depth, labels, (200, 280), REAL_INTRINSICS)


def check_mask_noise(obj: Any) -> None:
    """``corrupt(window, rng)`` returns ``(depth_mm (h, w) uint16, mask (h, w) bool)``; the same
    seed gives the same result; a ``strength`` attribute ≥ 0."""
    window = tiny_window()
    assert isinstance(getattr(obj, "strength", None), (int, float)) and obj.strength >= 0, \
        "a mask-noise model needs a numeric strength attribute ≥ 0"
    depth, mask = obj.corrupt(window, np.random.default_rng(0))
    assert isinstance(depth, np.ndarray) and depth.shape == window.depth.shape and depth.dtype == np.uint16, \
        f"corrupt() must return the depth as a {window.depth.shape} uint16 array"
    assert isinstance(mask, np.ndarray) and mask.shape == window.depth.shape and mask.dtype == bool, \
        f"corrupt() must return the mask as a {window.depth.shape} bool array"
    again_depth, again_mask = obj.corrupt(window, np.random.default_rng(0))
    assert np.array_equal(depth, again_depth) and np.array_equal(mask, again_mask), \
        "corrupt() differs with the same generator seed"
    assert window.labels.sum() == tiny_window().labels.sum(), "corrupt() must not modify the window"


def check_cloud_filter(obj: Any) -> None:
    """Clouds ``(B, N, 3)`` in, the same shape out plus a kept fraction ``(B,)`` in (0, 1]; a
    compact cloud comes back unchanged; the output points are input points."""
    batch = fake_object_batch(3, 128)
    points = batch["points"]
    out, kept = obj(points)
    assert isinstance(out, torch.Tensor) and out.shape == points.shape, \
        f"a cloud filter must return clouds of shape {tuple(points.shape)}"
    assert isinstance(kept, torch.Tensor) and kept.shape == (points.shape[0],), "the kept fraction must be (B,)"
    assert bool(((kept > 0) & (kept <= 1)).all()), "the kept fraction must be in (0, 1]"
    member = (out[:, :, None, :] == points[:, None, :, :]).all(-1).any(-1).all()
    assert bool(member), "a cloud filter must return points of the input cloud"
    ball = torch.nn.functional.normalize(torch.randn(2, 256, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    compact = 0.05 * ball + torch.tensor([0.0, 0.0, 0.7])
    same, _ = obj(compact)
    assert torch.equal(same, compact), "a cloud filter must leave a compact cloud (a 5 cm sphere) unchanged"



def check_scorer(obj: Any) -> None:
    """``(local (M, P, 3), half (M, 3))`` → finite scores ``(M, 2)`` that depend on the points,
    with an int ``num_points`` (P) and gradients for every parameter (``stage=scorer`` trains it)."""
    n = getattr(obj, "num_points", None)
    assert isinstance(n, int) and n > 0, "a scorer needs an int attribute num_points > 0"
    g = torch.Generator().manual_seed(0)
    local = torch.randn(5, n, 3, generator=g) * 0.05
    half = torch.full((5, 3), 0.05)
    scores = obj(local, half)
    assert scores.shape == (5, 2), f"scores shape {tuple(scores.shape)}, expected (5, 2)"
    assert torch.isfinite(scores).all(), "scores must be finite"
    turned = local[..., [1, 0, 2]] * torch.tensor([-1.0, 1.0, 1.0])  # the same cloud in another frame
    assert not torch.allclose(obj(turned, half), scores), "the scores must depend on the frame's points"
    scores.sum().backward()
    params = list(obj.parameters())
    assert params and all(p.grad is not None for p in params), "every parameter of a scorer must get a gradient"

def check_named_model(obj: Any) -> None:
    """The path of a checkpoint file that loads as a pose model."""
    from pathlib import Path

    from rfmpose.inference.checkpoints import load_pose_model

    assert isinstance(obj, Path) and obj.is_file(), f"a named model must return a checkpoint path, got {obj!r}"
    model, info = load_pose_model(obj)
    assert isinstance(info["stage"], str) and model is not None


def check_recipe(obj: Any) -> None:
    """A training recipe: a :class:`~rfmpose.training.recipe.Recipe` subclass (so a
    LightningModule) with a ``stage`` name and its own ``from_config(cfg)``."""
    from rfmpose.training.recipe import Recipe

    assert isinstance(obj, type) and issubclass(obj, Recipe), f"a recipe must be a Recipe subclass, got {obj!r}"
    assert isinstance(obj.stage, str) and obj.stage, "a recipe needs its stage name in the class attribute stage"
    assert obj.from_config.__func__ is not Recipe.from_config.__func__, "a recipe must implement from_config(cfg)"


#: Kinds whose registered object is checked as it is (a class), not built.
UNBUILT_KINDS = ("recipe",)

CHECKS: dict[str, Callable[[Any], None]] = {
    "size_head": check_size_head,
    "pose": check_pose,
    "integrator": check_integrator,
    "ranker": check_ranker,
    "aggregator": check_aggregator,
    "encoder": check_encoder,
    "estimator": check_estimator,
    "datamodule": check_datamodule,
    "exploration": check_exploration,
    "mask_noise": check_mask_noise,
    "cloud_filter": check_cloud_filter,
    "scorer": check_scorer,
    "named_model": check_named_model,
    "recipe": check_recipe,
}


def check_component(kind: str, name: str, **kwargs: Any) -> Any:
    """Build ``name`` of ``kind`` through the registry and run the contract check of its kind.

    Returns:
        The built component.
    """
    obj = registry.get(kind, name) if kind in UNBUILT_KINDS else registry.build(kind, {"name": name, **kwargs})
    CHECKS[kind](obj)
    return obj
