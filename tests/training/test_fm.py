"""Flow-matching stage: the loss, the schedules, EMA, sampling, checkpoints, the fit task."""

from __future__ import annotations

import math
import os

import lightning as L
import pytest
import torch
from omegaconf import OmegaConf

import rfmpose
from rfmpose.errors import UserError
from rfmpose.geometry.rotations import random_rotation
from rfmpose.training.fm import FlowMatchingModule, cfm_loss, lr_factor, sample_times

TINY_ENCODER = {"name": "pointnet", "widths": [16, 32]}
TINY_VELOCITY = {"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32}


def tiny_module(model=None, loss=None, optim=None, validation=None):
    """A tiny stage-1 module; each section's entries update the tiny defaults."""
    return FlowMatchingModule({"encoder": TINY_ENCODER, "velocity": TINY_VELOCITY, **(model or {})},
                              loss={"repeats": 3, **(loss or {})}, optim={"warmup_steps": 2, **(optim or {})},
                              validation={"num_candidates": 4, "steps": 3, **(validation or {})})


def test_loss_is_zero_for_the_exact_velocity():
    # One data point per condition: the exact field is (x1 - x) / (1 - t), equal to x1 - x0
    # on every path point, so the CFM loss vanishes; any other field has positive loss.
    g = torch.Generator().manual_seed(0)
    x1 = torch.randn(5, 9, generator=g)
    x0 = torch.randn(5, 7, 9, generator=g)
    t = torch.rand(5, 7, generator=g) * 0.99
    exact = cfm_loss(lambda x, tt: (x1[:, None] - x) / (1 - tt[..., None]), x1, x0, t)
    assert exact.item() < 1e-8
    wrong = cfm_loss(lambda x, tt: torch.zeros_like(x), x1, x0, t)
    assert wrong.item() == pytest.approx((x1[:, None] - x0).square().sum(-1).mean().item(), rel=1e-5)


def test_time_sampling():
    u = sample_times((1000,), "uniform")
    ln = sample_times((1000,), "logit_normal", mean=0.0, std=1.0)
    assert 0 <= u.min() and u.max() < 1 and 0 < ln.min() and ln.max() < 1
    assert abs(ln.mean().item() - 0.5) < 0.05 and ln.std() < u.std()
    with pytest.raises(ValueError):
        sample_times((3,), "beta")


def test_lr_schedule():
    assert lr_factor(0, warmup_steps=10) == pytest.approx(0.1)
    assert lr_factor(9, warmup_steps=10) == pytest.approx(1.0)
    assert lr_factor(10 + 100, warmup_steps=10, decay_rate=0.5, decay_steps=100) == pytest.approx(0.5)
    cos = dict(warmup_steps=0, schedule="cosine", total_steps=100, min_lr_ratio=0.1)
    assert lr_factor(0, **cos) == pytest.approx(1.0)
    assert lr_factor(50, **cos) == pytest.approx(0.55)
    assert lr_factor(100, **cos) == pytest.approx(0.1)
    assert lr_factor(5, schedule="constant", warmup_steps=0) == 1.0


def test_ema_tracks_weights_with_warmup():
    m = tiny_module(optim={"ema_decay": 0.9})
    p, e = next(m.net.parameters()), next(m.ema_net.parameters())
    assert torch.equal(p, e)
    with torch.no_grad():
        p.add_(1.0)
    m.update_ema()  # n = 0: decay min(0.9, 1/10) = 0.1
    assert torch.allclose(e, p - 0.1, atol=1e-6)
    assert int(m.ema_updates) == 1
    assert not any(q.requires_grad for q in m.ema_net.parameters())


def test_sample_candidates_shapes_and_start_pose():
    torch.manual_seed(0)
    m = tiny_module().eval()
    pts = torch.randn(2, 32, 3) * 0.05 + 0.5
    out = m.inference_net.sample(pts, num_candidates=5, steps=3, return_path=True)
    assert out["R"].shape == (2, 5, 3, 3) and out["t"].shape == (2, 5, 3)
    assert out["x"].shape == (2, 5, 9) and out["path"].shape == (4, 2, 5, 9)
    eye = torch.eye(3).expand(2, 5, 3, 3)
    assert torch.allclose(out["R"].transpose(-1, -2) @ out["R"], eye, atol=1e-5)
    # The untrained net has zero velocity, so integrating from t0 keeps x_t0 exactly:
    # x_t0 = t0 * x_init + (1 - t0) * eps; with t0 close to 1 the start pose dominates.
    rot, trans = random_rotation(2), pts.mean(1) + 0.01
    x_init = m.net.encode_pose(rot, trans, pts)
    g = torch.Generator().manual_seed(1)
    near = m.inference_net.sample(pts, 4, 2, x_init=x_init, t0=0.999, generator=g)
    assert torch.allclose(near["R"], rot[:, None].expand(2, 4, 3, 3), atol=1e-2)
    assert torch.allclose(near["t"], trans[:, None].expand(2, 4, 3), atol=1e-3)
    g = torch.Generator().manual_seed(1)
    eps = torch.randn(2, 4, 9, generator=g)
    mid = m.inference_net.sample(pts, 4, 2, x_init=x_init, t0=0.7, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(mid["x"], 0.7 * x_init[:, None] + 0.3 * eps, atol=1e-6)
    with pytest.raises(ValueError):
        m.inference_net.sample(pts, 2, 2, t0=0.5)


def test_training_lowers_the_loss(fake_dm):
    # A few dozen steps on one fixed batch: the loss must drop well below its start.
    torch.manual_seed(0)
    m = tiny_module(loss={"repeats": 8}, optim={"warmup_steps": 1, "lr": 3e-3, "ema_decay": 0.0})
    batch = next(iter(fake_dm.train_dataloader()))
    opt = m.configure_optimizers()["optimizer"]
    torch.manual_seed(1)
    start = sum(m.losses(batch)["total"].item() for _ in range(5)) / 5
    for _ in range(60):
        opt.zero_grad()
        m.losses(batch)["total"].backward()
        opt.step()
    torch.manual_seed(1)
    end = sum(m.losses(batch)["total"].item() for _ in range(5)) / 5
    assert end < 0.75 * start


def test_fit_checkpoint_load_estimate(tmp_path, fake_dm):
    torch.manual_seed(0)
    m = tiny_module()
    from rfmpose.tasks.fit import _atomic_checkpoint_class

    ckpt = _atomic_checkpoint_class()(dirpath=str(tmp_path), save_last=True, monitor="val/5deg2cm",
                                      mode="max", filename="best", auto_insert_metric_name=False)
    trainer = L.Trainer(max_epochs=1, limit_train_batches=3, limit_val_batches=1, logger=False, callbacks=[ckpt],
                        enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, accelerator="cpu", devices=1)
    before = [p.detach().clone() for p in m.net.parameters()]
    trainer.fit(m, datamodule=fake_dm)
    assert any(not torch.equal(a, b) for a, b in zip(before, m.net.parameters()))
    assert int(m.ema_updates) == 3
    assert "val/5deg2cm" in trainer.callback_metrics and "val/10deg5cm" in trainer.callback_metrics
    path = tmp_path / "last.ckpt"
    assert path.exists() and not list(tmp_path.glob("*.tmp"))
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert raw["rfmpose"] == {"stage": "fm", "version": rfmpose.__version__, "format": 2,
                              "model": m.net.spec, "num_points": None}
    assert set(raw["hyper_parameters"]) == {"model", "loss", "optim", "validation", "num_points"}
    assert raw["hyper_parameters"]["loss"]["repeats"] == 3 and raw["hyper_parameters"]["optim"]["warmup_steps"] == 2
    assert any(k.startswith("ema_net.") for k in raw["state_dict"])

    loaded = FlowMatchingModule.load_from_checkpoint(str(path), map_location="cpu").eval()
    assert loaded.loss_settings == m.loss_settings and loaded.optim_settings == m.optim_settings
    assert loaded.validation == m.validation
    for a, b in zip(m.ema_net.parameters(), loaded.ema_net.parameters()):
        assert torch.equal(a, b)
    assert loaded.inference_net is loaded.ema_net
    batch = next(iter(fake_dm.val_dataloader()))
    out = loaded.inference_net.estimate(batch, {"num_candidates": 6, "steps": 2}, return_candidates=True)
    assert out["R"].shape == (4, 3, 3) and out["t"].shape == (4, 3)
    assert out["candidates_R"].shape == (4, 6, 3, 3)
    # The estimate is the aggregate of the candidates (markley of K = 1 is the candidate).
    one = loaded.inference_net.estimate(batch, {"num_candidates": 1, "steps": 2, "aggregator": "mean", "ranker": "random"}, return_candidates=True)
    assert torch.allclose(one["R"], one["candidates_R"][:, 0], atol=1e-5)
    assert torch.allclose(one["t"], one["candidates_t"][:, 0], atol=1e-6)
    oracle = loaded.inference_net.estimate(batch, {"num_candidates": 6, "steps": 2, "ranker": "oracle", "keep_ratio": 0.5})
    assert oracle["R"].shape == (4, 3, 3)
    with pytest.raises(UserError, match="critic"):
        loaded.inference_net.estimate(batch, {"num_candidates": 2, "steps": 1, "ranker": "value"})
    # inference loads the same EMA weights without Lightning
    from rfmpose.inference.checkpoints import load_pose_model

    model, info = load_pose_model(path)
    assert info["stage"] == "fm" and model.spec == m.net.spec
    for key, value in m.ema_net.state_dict().items():
        assert torch.equal(model.state_dict()[key], value), key


def _compose(tmp_path, *overrides):
    from rfmpose.cli import compose_config

    cfg = compose_config("fit", ["debug=fast", "sampling.num_candidates=3", "sampling.steps=2",
                                 "encoder.widths=[16,32]", *overrides])
    cfg.data = OmegaConf.create({"name": "fake", "num_points": 64, "batch_size": 4,
                                 "train_size": 16, "val_size": 8})
    cfg.run_dir = str(tmp_path / "run")
    return cfg


def test_fit_task_writes_loadable_checkpoint(tmp_path, capsys):
    from rfmpose.inference.loading import load_estimator
    from rfmpose.tasks import fit

    cfg = _compose(tmp_path)
    assert fit.run(cfg) == 0
    out = capsys.readouterr().out
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert f"checkpoint: {last}" in out and "val/5deg2cm" in out
    assert list((tmp_path / "run" / "checkpoints").glob("best-*.ckpt"))
    assert (tmp_path / "run" / "csv" / "metrics.csv").exists()
    assert list((tmp_path / "run" / "tb").glob("events.*"))
    est = load_estimator(str(last), cfg=cfg)
    assert isinstance(est, rfmpose.PoseEstimator) and est.stage == "fm"
    assert (est.settings.num_candidates, est.settings.steps) == (3, 2)
    batch = next(iter(__import__("rfmpose_tests_training_fakes").FakeDataModule(
        num_points=64, batch_size=2).val_dataloader()))
    res = est.estimate_samples(batch)
    assert res["R"].shape == (2, 3, 3) and torch.isfinite(res["t"]).all()


def test_fit_resumes_from_last_checkpoint(tmp_path):
    from rfmpose.tasks import fit

    cfg = _compose(tmp_path, "trainer.max_steps=2", "trainer.limit_train_batches=2")
    assert fit.run(cfg) == 0
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert torch.load(last, weights_only=True)["global_step"] == 2
    cfg2 = _compose(tmp_path, "trainer.max_steps=4", "trainer.limit_train_batches=2",
                    "trainer.max_epochs=-1", f"stage.resume={last}")
    assert fit.run(cfg2) == 0
    ckpt = torch.load(last, weights_only=True)
    assert ckpt["global_step"] == 4 and int(ckpt["state_dict"]["ema_updates"]) == 4
    cfg3 = _compose(tmp_path, f"stage.resume={tmp_path / 'missing.ckpt'}")
    with pytest.raises(UserError, match="missing.ckpt"):
        fit.run(cfg3)


def test_fit_refuses_an_unknown_stage(tmp_path):
    from rfmpose.tasks import fit

    cfg = _compose(tmp_path)
    cfg.stage.name = "sft"
    with pytest.raises(UserError, match="unknown stage 'sft'"):
        fit.run(cfg)


def test_bad_settings_are_user_errors(tmp_path):
    from rfmpose.tasks import fit

    cfg = _compose(tmp_path, "+optim.no_such_option=1")
    with pytest.raises(UserError, match=r"stage=fm: unknown setting optim\.no_such_option"):
        fit.run(cfg)
    cfg = _compose(tmp_path, "loss.time_sampling=beta")
    with pytest.raises(UserError, match=r"loss\.time_sampling must be one of uniform, logit_normal, got 'beta'"):
        fit.run(cfg)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_settings_are_checked_per_section():
    with pytest.raises(ValueError, match=r"loss\.repeats must be >= 1, got 0"):
        tiny_module(loss={"repeats": 0})
    with pytest.raises(ValueError, match=r"optim\.ema_decay must be in \[0, 1\), got 1.0"):
        tiny_module(optim={"ema_decay": 1.0})
    with pytest.raises(ValueError, match=r"optim\.schedule must be one of"):
        tiny_module(optim={"schedule": "linear"})
    # a key of another section is unknown in this one
    with pytest.raises(ValueError, match=r"unknown setting loss\.ema_decay"):
        tiny_module(loss={"ema_decay": 0.9})
    m = tiny_module(loss={"size_weight": 0.25}, optim={"lr": 2e-3})
    assert (m.loss_settings.size_weight, m.optim_settings.lr, m.loss_settings.repeats) == (0.25, 2e-3, 3)


def test_sampling_encodes_each_object_once():
    m = tiny_module().eval()
    calls = []
    m.ema_net.encoder.register_forward_hook(lambda mod, inp, out: calls.append(inp[0].shape[0]))
    m.inference_net.sample(torch.randn(3, 32, 3), num_candidates=7, steps=4)
    assert calls == [3]  # one encoder pass over the 3 objects, not 3 x 7 x 4


@pytest.mark.slow
def test_cli_fit_debug_fast_on_the_tiny_synthetic_world(tmp_path):
    # The README's smoke run, in-process: generates the tiny world, trains 5 steps.
    from rfmpose.cli import main
    from rfmpose.inference.loading import load_estimator

    run_dir = tmp_path / "run"
    code = main(["fit", "stage=fm", "debug=fast", f"run_dir={run_dir}",
                 f"data.root={tmp_path / 'world'}"])
    assert code == 0
    last = run_dir / "checkpoints" / "last.ckpt"
    assert last.exists()
    assert load_estimator(str(last)).model.spec["encoder"]["name"] == "pointnet"


def test_gradients_are_clipped_in_the_module(fake_dm):
    norms = []

    class Record(L.Callback):
        def on_train_start(self, trainer, pl_module):
            def post(opt, args, kwargs):
                grads = [p.grad for g in opt.param_groups for p in g["params"] if p.grad is not None]
                norms.append(torch.linalg.vector_norm(torch.stack([x.norm() for x in grads])).item())

            trainer.optimizers[0].register_step_post_hook(post)

    m = tiny_module(optim={"clip_grad_norm": 1e-3})
    trainer = L.Trainer(max_steps=2, limit_val_batches=0, logger=False, callbacks=[Record()],
                        enable_progress_bar=False, enable_model_summary=False,
                        enable_checkpointing=False, accelerator="cpu", devices=1)
    trainer.fit(m, datamodule=fake_dm)
    assert len(norms) == 2 and all(n == pytest.approx(1e-3, rel=1e-3) for n in norms)


def test_init_from_starts_both_networks_from_a_stage1_checkpoint_and_refuses_another_shape():
    import torch

    from rfmpose.api import DEFAULT_MODEL
    from rfmpose.cli import compose_config
    from rfmpose.errors import UserError
    from rfmpose.inference.checkpoints import load_pose_model
    from rfmpose.training.fm import FlowMatchingModule

    # the bundled model's own recipe (its pcn encoder), as a user continuing it would compose it
    module = FlowMatchingModule.from_config(compose_config("fit", ["stage=fm", "experiment=bundled",
                                                                   f"init_from={DEFAULT_MODEL}"]))
    source, _ = load_pose_model(DEFAULT_MODEL)
    for net in (module.net, module.ema_net):
        assert all(torch.equal(a, b) for a, b in zip(net.velocity.state_dict().values(),
                                                     source.velocity.state_dict().values()))
    with pytest.raises(UserError, match="do not fit this run's") as info:
        FlowMatchingModule.from_config(compose_config("fit", ["stage=fm", "experiment=bundled", f"init_from={DEFAULT_MODEL}",
                                                              "model.velocity.hidden_dim=128"]))
    assert "\n" not in str(info.value)
    with pytest.raises(UserError, match="its encoder is pcn, this run's pointnet.*add encoder=pcn") as info:
        FlowMatchingModule.from_config(compose_config("fit", ["stage=fm", "encoder=pointnet", f"init_from={DEFAULT_MODEL}"]))
    assert "\n" not in str(info.value)
