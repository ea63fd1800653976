"""The scorer recipe (``rfmpose fit stage=scorer``): it learns the order of the frozen flow's own
candidates, changes nothing else of the model, and the checkpoint it writes ranks by its scorer."""

from __future__ import annotations

import lightning
import pytest
import torch
from omegaconf import OmegaConf

from rfmpose.errors import UserError
from rfmpose.inference.checkpoints import load_pose_model
from rfmpose.testing.contracts import fake_object_batch
from rfmpose.training.fm import FlowMatchingModule
from rfmpose.training.scorer import ScorerModule

TINY_SCORER = {"name": "frame_pointnet", "num_points": 16, "width": 16, "hidden_dim": 32}


def _tiny_fm(tmp_path, size_head=True):
    spec = {"encoder": {"name": "pointnet", "widths": [16, 32]}}
    if size_head:
        spec["size_head"] = {"name": "mlp", "hidden_dim": 16}
    fm = FlowMatchingModule(spec, loss={"repeats": 2}, optim={"ema_decay": 0.9})
    with torch.no_grad():  # non-zero output heads, so that the candidates differ
        for layer in fm.ema_net.velocity.out:
            layer.weight.normal_(0.0, 0.3)
    ckpt = {"hyper_parameters": dict(fm.hparams), "state_dict": fm.state_dict(),
            "pytorch-lightning_version": lightning.__version__}
    fm.on_save_checkpoint(ckpt)
    path = tmp_path / "fm.ckpt"
    torch.save(ckpt, path)
    return path


def test_the_scorer_learns_the_order_of_its_candidates(tmp_path):
    torch.manual_seed(0)
    module = ScorerModule.from_checkpoint(str(_tiny_fm(tmp_path)), network=TINY_SCORER, train_candidates=8, steps=2,
                                          lr=3e-3, warmup_steps=0)
    frozen = {k: v.clone() for k, v in module.net.state_dict().items() if not k.startswith("scorer.")}
    batch = fake_object_batch(6, 64, seed=1)
    opt = torch.optim.Adam(module.net.scorer.parameters(), lr=3e-3)
    module.train()
    losses, tops = [], []
    for _ in range(80):
        torch.manual_seed(5)  # the same candidates every step: the scorer must fit their order
        loss, stats = module.scorer_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        tops.append((float(stats["top_rot_err_deg"]), float(stats["mean_rot_err_deg"])))
    assert losses[-1] < 0.8 * losses[0]
    top, mean = tops[-1]
    assert top < mean  # the top-scored candidate is better than the average one
    assert not module.net.training and module.net.scorer.training
    for key, value in module.net.state_dict().items():
        if key in frozen:
            assert torch.equal(value, frozen[key]), key


def test_fit_refinement_also_fits_the_candidates_of_the_refinement_pass(tmp_path):
    """With ``fit_refinement`` each step runs the first pass, then the inference's refinement
    pass from the estimate that pass gives, and adds the loss of its candidates."""
    path = str(_tiny_fm(tmp_path))
    refine = {"passes": 1, "start": 0.9, "steps": 3}
    plain = ScorerModule.from_checkpoint(path, validation={"refine": refine}, network=TINY_SCORER,
                                         train_candidates=8, steps=2, fit_refinement=False)
    fitted = ScorerModule.from_checkpoint(path, validation={"refine": refine}, network=TINY_SCORER,
                                          train_candidates=8, steps=2, fit_refinement=True)
    fitted.net.scorer.load_state_dict(plain.net.scorer.state_dict())
    calls = []
    sample = fitted.net.sample

    def recorded(points, k, steps, **kwargs):
        out = sample(points, k, steps, **kwargs)
        calls.append((steps, kwargs["t0"], kwargs["x_init"], out))
        return out

    fitted.net.sample = recorded
    batch = fake_object_batch(6, 64, seed=1)
    torch.manual_seed(3)
    loss_plain, stats_plain = plain.scorer_loss(batch)
    torch.manual_seed(3)
    loss, stats = fitted.scorer_loss(batch)
    assert [(steps, t0) for steps, t0, _, _ in calls] == [(2, 0.0), (3, 0.9)]
    first = calls[0][3]
    with torch.no_grad():
        scores = fitted.net.candidate_scores(torch.as_tensor(batch["points"]),
                                             first["R"], first["t"], first["size"])
        expected = fitted._estimate_from(first, scores, batch, torch.as_tensor(batch["points"]))
    torch.testing.assert_close(calls[1][2], expected)
    assert torch.equal(stats["top_rot_err_deg"], stats_plain["top_rot_err_deg"])
    assert float(loss) > float(loss_plain) and "refined_top_trans_err_cm" in stats
    # started near one pose, the refined candidates are closer to each other than the first pass's
    spread = [float(c[3]["t"].std(1).mean()) for c in calls]
    assert spread[1] < 0.5 * spread[0]
    loss.backward()
    assert all(p.grad is not None for p in fitted.net.scorer.parameters())


def _compose(tmp_path, init_from, *overrides):
    from rfmpose.cli import compose_config

    cfg = compose_config("fit", ["stage=scorer", f"init_from={init_from}", "sampling.num_candidates=4",
                                 "sampling.steps=2", "scorer.train_candidates=4",
                                 "+scorer.network.num_points=16", "+scorer.network.width=16",
                                 "trainer.max_epochs=1", "trainer.check_val_every_n_epoch=1", *overrides])
    cfg.data = OmegaConf.create({"name": "fake", "num_points": 64, "batch_size": 4, "train_size": 8, "val_size": 4})
    cfg.run_dir = str(tmp_path / "run")
    return cfg


def test_fit_stage_scorer_writes_a_model_that_ranks_by_its_scorer(tmp_path, capsys):
    from rfmpose.tasks import fit

    fm_path = _tiny_fm(tmp_path)
    cfg = _compose(tmp_path, fm_path)
    assert fit.run(cfg) == 0
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert "val/5deg2cm" in capsys.readouterr().out
    model, info = load_pose_model(last)
    source, _ = load_pose_model(fm_path)
    assert info["stage"] == "scorer" and model.scorer is not None and model.scorer.num_points == 16
    # the init_from model's spec, with the config's cloud filter (as stage=ppo takes it)
    assert {k: v for k, v in model.spec.items() if k != "scorer"} == {**source.spec, "cloud_filter": {"name": "trim"}}
    for key, value in source.state_dict().items():  # the flow is the init_from model's
        assert torch.equal(model.state_dict()[key], value), key
    batch = fake_object_batch(3, 64, seed=2)
    out = model.estimate(batch, {"num_candidates": 6, "steps": 2}, return_candidates=True, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out["candidates_score_rot"], out["candidates_s_rot"])  # auto ranked by the scorer
    same = model.estimate(batch, {"num_candidates": 6, "steps": 2, "ranker": "scorer"}, generator=torch.Generator().manual_seed(0))
    assert torch.equal(same["R"], out["R"])
    # a scorer checkpoint initialises another scorer fit (its scorer replaced)
    again = ScorerModule.from_checkpoint(str(last), network=TINY_SCORER)
    assert again.net.scorer.point[-1].out_features == 16


def test_refusals(tmp_path):
    from rfmpose.tasks import fit

    with pytest.raises(UserError, match="stage=scorer needs init_from"):
        fit.run(_compose(tmp_path, "null"))
    with pytest.raises(UserError, match="no size head"):
        ScorerModule.from_checkpoint(str(_tiny_fm(tmp_path, size_head=False)))
    with pytest.raises(UserError, match=r"scorer\.tau_rot_deg must be > 0"):
        fit.run(_compose(tmp_path, _tiny_fm(tmp_path), "scorer.tau_rot_deg=0"))
    model, _ = load_pose_model(_tiny_fm(tmp_path))
    with pytest.raises(UserError, match="ranker=scorer needs a model with a scorer"):
        model.estimate(fake_object_batch(2, 64), {"num_candidates": 4, "steps": 2, "ranker": "scorer"})
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_a_scorer_checkpoint_starts_stage_one_and_stage_two_without_its_scorer(tmp_path):
    from rfmpose.training.ppo import PPOModule

    module = ScorerModule.from_checkpoint(str(_tiny_fm(tmp_path)), network=TINY_SCORER)
    path = tmp_path / "scorer.ckpt"
    ckpt = {"hyper_parameters": dict(module.hparams), "state_dict": module.state_dict(),
            "pytorch-lightning_version": lightning.__version__}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)
    flow, info = load_pose_model(path, expect_stage="fm", option="init_from")
    assert info["stage"] == "scorer" and flow.scorer is None and "scorer" not in flow.spec
    ppo = PPOModule.from_fm_checkpoint(str(path), critic_hidden_dim=16, critic_points=4)
    assert ppo.net.scorer is None
    for key, value in flow.velocity.state_dict().items():
        assert torch.equal(ppo.net.velocity.state_dict()[key], value), key
    fm = FlowMatchingModule({"encoder": {"name": "pointnet", "widths": [16, 32]},
                             "size_head": {"name": "mlp", "hidden_dim": 16}})
    fm.start_from(str(path))  # continued stage-1 training from it
    assert torch.equal(fm.net.velocity.out[0].weight, flow.velocity.out[0].weight)


def test_stage_scorer_resumes_from_its_last_checkpoint(tmp_path):
    from rfmpose.tasks import fit

    fm_path = _tiny_fm(tmp_path)
    assert fit.run(_compose(tmp_path, fm_path, "trainer.max_steps=2", "trainer.limit_train_batches=2")) == 0
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert torch.load(last, weights_only=True)["global_step"] == 2
    assert fit.run(_compose(tmp_path, fm_path, "trainer.max_steps=4", "trainer.limit_train_batches=2",
                            "trainer.max_epochs=-1", f"stage.resume={last}")) == 0
    assert torch.load(last, weights_only=True)["global_step"] == 4
    with pytest.raises(UserError, match="stage=fm checkpoint; this run is stage=scorer"):
        fit.run(_compose(tmp_path, fm_path, f"stage.resume={fm_path}"))
