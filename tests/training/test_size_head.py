"""The size head: trained with the flow in stage 1, frozen in stage 2, carried by every output,
and absent from (but harmless to) old-layout checkpoints written before it existed."""

from __future__ import annotations

import pytest
import torch

import rfmpose
from rfmpose.inference.checkpoints import load_pose_model
from rfmpose.inference.loading import load_estimator
from rfmpose.testing.contracts import fake_object_batch
from rfmpose.training.fm import FlowMatchingModule
from rfmpose.training.ppo import PPOModule

fakes = __import__("rfmpose_tests_training_fakes")

TINY_ENCODER = {"name": "pointnet", "widths": [16, 32]}
TINY_VELOCITY = {"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32}


def tiny(size_head=None, loss=None, optim=None):
    return FlowMatchingModule({"encoder": TINY_ENCODER, "velocity": TINY_VELOCITY, "size_head": size_head},
                              loss={"repeats": 2, **(loss or {})}, optim={"warmup_steps": 1, **(optim or {})},
                              validation={"num_candidates": 3, "steps": 2})


def _save(module, path):
    """A stage-1 checkpoint as Lightning writes it (the module marks it)."""
    ckpt = {"hyper_parameters": dict(module.hparams), "state_dict": module.state_dict()}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)
    return path


def test_head_shapes_and_joint_loss():
    m = tiny({"name": "mlp", "hidden_dim": 16}, loss={"size_weight": 0.5})
    assert m.net.size is not None and m.ema_net.size is not None
    batch = fake_object_batch(3, 64)
    torch.manual_seed(0)
    losses = m.losses(batch)
    assert set(losses) == {"cfm", "size", "total"}
    assert torch.allclose(losses["total"], losses["cfm"] + 0.5 * losses["size"])
    out = m.inference_net.estimate(batch, {"num_candidates": 4, "steps": 2})
    assert out["size"].shape == (3, 3) and (out["size"] > 0).all()
    # Before training the head predicts its prior (0.15 m) for every side.
    assert torch.allclose(out["size"], torch.full((3, 3), 0.15), atol=1e-5)
    # without a head: no size loss, no size
    plain = tiny()
    assert plain.net.size is None and set(plain.losses(batch)) == {"cfm", "total"}
    assert "size" not in plain.inference_net.estimate(batch, {"num_candidates": 2, "steps": 1})


def test_the_size_loss_trains_the_head_and_the_encoder():
    torch.manual_seed(0)
    m = tiny({"name": "mlp", "hidden_dim": 32}, optim={"ema_decay": 0.0, "lr": 3e-3})
    batch = fake_object_batch(8, 64)
    opt = m.configure_optimizers()["optimizer"]
    enc_before = [p.detach().clone() for p in m.net.encoder.parameters()]
    start = float(m.losses(batch)["size"])
    for _ in range(80):
        opt.zero_grad()
        m.losses(batch)["size"].backward()
        opt.step()
    assert float(m.losses(batch)["size"]) < 0.5 * start
    assert any(not torch.equal(a, b) for a, b in zip(enc_before, m.net.encoder.parameters()))


@pytest.mark.parametrize("size_head", [None, {"name": "mlp", "hidden_dim": 16}])
def test_an_old_layout_fm_checkpoint_loads_its_moving_average(tmp_path, size_head):
    """A checkpoint written before the model/recipe split (flat hyper-parameters, ``net.*`` and
    ``ema_net.*``); without a size head it is one from before size heads (no ``size_head`` or
    ``size_weight`` hyper-parameter)."""
    drop = ("size_head", "size_weight") if size_head is None else ()
    old = fakes.old_fm_checkpoint(tmp_path / "old.ckpt", drop=drop, encoder=TINY_ENCODER, velocity=TINY_VELOCITY,
                                  size_head=size_head, num_points=64)
    model, info = load_pose_model(tmp_path / "old.ckpt")
    assert info == {"stage": "fm", "num_points": 64, "path": str(tmp_path / "old.ckpt")}
    assert model.spec["encoder"] == TINY_ENCODER and model.spec["velocity"] == TINY_VELOCITY
    assert (model.size is None) == (size_head is None) and model.critic is None
    # every weight is the moving average's (inference ran it), none the raw weights'
    state = model.state_dict()
    assert set(state) == set(old["ema_net"].state_dict())
    for key, value in old["ema_net"].state_dict().items():
        assert torch.equal(state[key], value), key
    assert any(not torch.equal(state[k], v) for k, v in old["net"].state_dict().items())
    # and it estimates what those weights define
    ema, batch = old["ema_net"], fake_object_batch(2, 64)
    points = batch["points"]
    g = torch.Generator().manual_seed(5)
    x, cond = torch.randn(2, 4, 9, generator=g), ema["velocity"].condition(ema["encoder"](points))
    for step in range(3):
        x = x + ema["velocity"].velocity(x, step / 3, cond) / 3
    out = model.sample(points, 4, 3, generator=torch.Generator().manual_seed(5))
    assert torch.allclose(out["x"], x, atol=1e-5)
    est = load_estimator(str(tmp_path / "old.ckpt"))
    assert isinstance(est, rfmpose.PoseEstimator) and est.num_points == 64
    res = est.estimate_samples(batch)
    assert res["R"].shape == (2, 3, 3) and ("size" in res) == (size_head is not None)
    if size_head is not None:
        assert torch.allclose(res["size"], ema["size"](ema["encoder"](points)), atol=1e-6)
    # with the average switched off, inference ran the raw weights
    no_ema = fakes.old_fm_checkpoint(tmp_path / "no_ema.ckpt", drop=drop, encoder=TINY_ENCODER, velocity=TINY_VELOCITY,
                                     size_head=size_head, ema_decay=0.0)
    raw, _ = load_pose_model(tmp_path / "no_ema.ckpt")
    for key, value in no_ema["net"].state_dict().items():
        assert torch.equal(raw.state_dict()[key], value), key


@pytest.mark.parametrize("train_encoder", [False, True])
def test_ppo_keeps_the_size_head_frozen_and_reports_sizes(tmp_path, train_encoder):
    fm = tiny({"name": "mlp", "hidden_dim": 16}, optim={"ema_decay": 0.9})
    with torch.no_grad():
        for layer in fm.ema_net.velocity.out:
            layer.weight.normal_(0.0, 0.05)
        fm.ema_net.size.mlp[-1].weight.normal_(0.0, 0.05)
    path = _save(fm, tmp_path / "fm.ckpt")
    ppo = PPOModule.from_fm_checkpoint(str(path), rollouts_per_object=2, rollout_steps=3, critic_warmup_updates=0,
                                       minibatch_size=8, train_encoder=train_encoder)
    for a, b in zip(fm.ema_net.size.parameters(), ppo.net.size.parameters()):
        assert torch.equal(a, b)
    # with train_encoder the head reads a frozen copy of the stage-1 encoder
    assert (ppo.net.size_encoder is not None) == train_encoder
    batch = fake_object_batch(4, 64)
    before = [p.detach().clone() for p in ppo.net.size.parameters()]
    vel_before = [p.detach().clone() for p in ppo.net.velocity.parameters()]
    enc_before = [p.detach().clone() for p in ppo.net.encoder.parameters()]
    ppo.ppo_update(batch)
    assert all(torch.equal(a, b) for a, b in zip(before, ppo.net.size.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(vel_before, ppo.net.velocity.parameters()))
    encoder_moved = any(not torch.equal(a, b) for a, b in zip(enc_before, ppo.net.encoder.parameters()))
    assert encoder_moved == train_encoder
    out = ppo.net.estimate(batch, {"num_candidates": 4, "steps": 3})
    expected = fm.ema_net.size(fm.ema_net.encoder(batch["points"]))
    assert torch.allclose(out["size"], expected, atol=1e-6)
