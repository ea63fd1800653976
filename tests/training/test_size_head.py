"""The size head: trained with the flow in stage 1, frozen in stage 2, carried by every output,
and absent from (but harmless to) checkpoints written before it existed."""

from __future__ import annotations

import lightning
import torch

from rfmpose.inference.loading import load_estimator
from rfmpose.testing.contracts import fake_object_batch
from rfmpose.training.fm import FlowMatchingModule
from rfmpose.training.ppo import PPOModule

TINY = dict(encoder={"name": "pointnet", "widths": [16, 32]},
            velocity={"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32},
            repeats=2, warmup_steps=1, val_num_candidates=3, val_steps=2)


def _save(module, path, drop=()):
    hp = {k: v for k, v in dict(module.hparams).items() if k not in drop}
    torch.save({"hyper_parameters": hp, "state_dict": module.state_dict(),
                "pytorch-lightning_version": lightning.__version__, "rfmpose": {"stage": "fm"}}, path)
    return path


def test_head_shapes_and_joint_loss():
    m = FlowMatchingModule(**TINY, size_head={"name": "mlp", "hidden_dim": 16}, size_weight=0.5)
    assert m.has_size_head and "size" in m.ema_net
    batch = fake_object_batch(3, 64)
    torch.manual_seed(0)
    losses = m.losses(batch)
    assert set(losses) == {"cfm", "size", "total"}
    assert torch.allclose(losses["total"], losses["cfm"] + 0.5 * losses["size"])
    out = m.estimate(batch, num_candidates=4, steps=2)
    assert out["size"].shape == (3, 3) and (out["size"] > 0).all()
    # Before training the head predicts its prior (0.15 m) for every side.
    assert torch.allclose(out["size"], torch.full((3, 3), 0.15), atol=1e-5)


def test_the_size_loss_trains_the_head_and_the_encoder():
    torch.manual_seed(0)
    m = FlowMatchingModule(**TINY, size_head={"name": "mlp", "hidden_dim": 32}, ema_decay=0.0, lr=3e-3)
    batch = fake_object_batch(8, 64)
    opt = m.configure_optimizers()["optimizer"]
    enc_before = [p.detach().clone() for p in m.net["encoder"].parameters()]
    start = float(m.losses(batch)["size"])
    for _ in range(80):
        opt.zero_grad()
        m.losses(batch)["size"].backward()
        opt.step()
    assert float(m.losses(batch)["size"]) < 0.5 * start
    assert any(not torch.equal(a, b) for a, b in zip(enc_before, m.net["encoder"].parameters()))


def test_checkpoint_without_a_size_head_still_loads(tmp_path):
    """A checkpoint from before size heads: no size_head/size_weight hyper-parameters."""
    old = FlowMatchingModule(**TINY)
    path = _save(old, tmp_path / "old.ckpt", drop=("size_head", "size_weight"))
    est = load_estimator(str(path))
    out = est.estimate(fake_object_batch(2, 64))
    assert out["R"].shape == (2, 3, 3) and "size" not in out


def test_ppo_keeps_the_size_head_frozen_and_reports_sizes(tmp_path):
    fm = FlowMatchingModule(**TINY, size_head={"name": "mlp", "hidden_dim": 16}, ema_decay=0.9)
    with torch.no_grad():
        for layer in fm.ema_net["velocity"].out:
            layer.weight.normal_(0.0, 0.05)
        fm.ema_net["size"].mlp[-1].weight.normal_(0.0, 0.05)
    path = _save(fm, tmp_path / "fm.ckpt")
    ppo = PPOModule.from_fm_checkpoint(str(path), rollouts_per_object=2, rollout_steps=3,
                                       critic_warmup_updates=0, minibatch_size=8)
    for a, b in zip(fm.ema_net["size"].parameters(), ppo.net["size"].parameters()):
        assert torch.equal(a, b)
    batch = fake_object_batch(4, 64)
    before = [p.detach().clone() for p in ppo.net["size"].parameters()]
    vel_before = [p.detach().clone() for p in ppo.net["velocity"].parameters()]
    ppo.ppo_update(batch)
    assert all(torch.equal(a, b) for a, b in zip(before, ppo.net["size"].parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(vel_before, ppo.net["velocity"].parameters()))
    out = ppo.estimate(batch, num_candidates=4, steps=3)
    expected = fm.ema_net["size"](fm.ema_net["encoder"](batch["points"]))
    assert torch.allclose(out["size"], expected, atol=1e-6)
