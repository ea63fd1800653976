"""The PPO stage: GAE, rewards, ratio = 1, the update's mechanics, the exploration strategies,
its settings, value-guided inference and the checkpoints it reads and writes."""

import math

import lightning
import pytest
import torch

from rfmpose.categories import CATEGORIES
from rfmpose.errors import UserError
from rfmpose.geometry import rotations as rot
from rfmpose.inference.checkpoints import load_pose_model
from rfmpose.models.pose_model import PoseModel
from rfmpose.registry import build
from rfmpose.training.fm import FlowMatchingModule
from rfmpose.training.ppo import PPOModule
from rfmpose.training.ppo import exploration as exploration_mod
from rfmpose.training.ppo.exploration import Rollout
from rfmpose.training.ppo.module import minibatches
from rfmpose.training.ppo.objectives import (
    action_sigma,
    explained_variance,
    gae,
    gaussian_log_prob,
    group_advantages,
    vector_pose_errors,
    step_rewards,
    symmetric_for,
)
from rfmpose.training.settings import PPOSettings, settings

fakes = __import__("rfmpose_tests_training_fakes")

TINY_ENCODER = {"name": "pointnet", "widths": [16, 32]}
TINY_VELOCITY = {"time_embed_dim": 16, "pose_embed_dim": 32, "hidden_dim": 32}


def test_gae_matches_a_hand_computed_example():
    rewards = torch.tensor([[1.0, 0.0, 2.0]])
    values = torch.tensor([[0.5, 1.0, 1.5]])
    lam = 0.5
    # deltas with V(s_3) = 0 and gamma = 1
    d = [1.0 + 1.0 - 0.5, 0.0 + 1.5 - 1.0, 2.0 + 0.0 - 1.5]  # 1.5, 0.5, 0.5
    a2 = d[2]
    a1 = d[1] + lam * a2
    a0 = d[0] + lam * a1
    adv, ret = gae(rewards, values, lam)
    assert torch.allclose(adv, torch.tensor([[a0, a1, a2]]))
    assert torch.allclose(ret, adv + values)
    # lambda = 1: the advantage is the undiscounted return minus the value
    adv1, ret1 = gae(rewards, values, 1.0)
    assert torch.allclose(ret1, torch.tensor([[3.0, 2.0, 2.0]]))


def test_rewards_and_bonus():
    r_rot, r_trans = step_rewards(torch.tensor([0.0, 5.0, 10.0]), torch.tensor([1.0, 2.0, 4.0]), 5.0, 2.0, 1.0)
    assert torch.allclose(r_rot, torch.tensor([2.0, math.exp(-1), math.exp(-2)]))
    assert torch.allclose(r_trans, torch.tensor([math.exp(-0.5) + 1, math.exp(-1), math.exp(-2)]))


def test_log_prob_is_a_mean_over_dimensions():
    mu = torch.zeros(2, 9)
    a = torch.full((2, 9), 0.2)
    lp = gaussian_log_prob(a, mu, 0.2)
    expected = -0.5 - math.log(0.2) - 0.5 * math.log(2 * math.pi)
    assert torch.allclose(lp, torch.full((2,), expected))
    assert lp.dtype == torch.float32


def test_explained_variance():
    t = torch.tensor([1.0, 2.0, 3.0])
    assert explained_variance(t, t) == pytest.approx(1.0)
    assert explained_variance(torch.zeros(3), t) == pytest.approx(0.0)


def _save(module, path):
    """A checkpoint as Lightning writes it (the module marks it)."""
    ckpt = {"hyper_parameters": dict(module.hparams), "state_dict": module.state_dict(),
            "pytorch-lightning_version": lightning.__version__}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)
    return ckpt


def _tiny_fm(tmp_path):
    fm = FlowMatchingModule({"encoder": {"name": "pointnet"}}, loss={"repeats": 2}, optim={"ema_decay": 0.9})
    with torch.no_grad():  # non-zero output heads, so the policy mean depends on x, t and the cloud
        for layer in fm.ema_net.velocity.out:
            layer.weight.normal_(0.0, 0.05)
    path = tmp_path / "fm.ckpt"
    _save(fm, path)
    return fm, path


def _batch(categories, handle=None, n=64, seed=0):
    from rfmpose.testing.contracts import fake_object_batch

    b = fake_object_batch(len(categories), n, seed=seed)
    b["category"] = torch.tensor([CATEGORIES.index(c) for c in categories])
    if handle is not None:
        b["handle_visible"] = torch.tensor(handle)
    return b


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


def _same(before, module):
    return all(torch.equal(a, b) for a, b in zip(before, module.parameters()))


def test_the_policy_starts_as_the_fm_ema_weights_in_one_model(tmp_path):
    fm, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), rollouts_per_object=2, rollout_steps=3, critic_points=8)
    for name in ("encoder", "velocity"):
        ema, policy = getattr(fm.ema_net, name).state_dict(), getattr(ppo.net, name).state_dict()
        assert ema.keys() == policy.keys() and all(torch.equal(ema[k], policy[k]) for k in ema), name
    # the moving average, not the raw weights (which kept the zero output heads)
    assert not _same(_params(fm.net.velocity), ppo.net.velocity)
    assert ppo.net.spec == {**fm.net.spec, "integrator": "euler", "critic": {"hidden_dim": 256, "num_points": 8},
                            "size_encoder": False}
    assert ppo.net.critic is not None and ppo.net.critic.num_points == 8 and ppo.net.size_encoder is None
    # one model holds every weight of the stage (no reference network, no second copy)
    assert set(ppo.state_dict()) == {f"net.{k}" for k in ppo.net.state_dict()} | {"updates"}


def test_foreign_checkpoint_is_refused(tmp_path):
    path = tmp_path / "x.ckpt"
    torch.save({"rfmpose": {"stage": "ppo"}, "state_dict": {}, "hyper_parameters": {}}, path)
    with pytest.raises(UserError, match="expected a stage=fm checkpoint"):
        PPOModule.from_fm_checkpoint(str(path))


def test_rewards_use_the_symmetric_error_for_symmetric_objects():
    """A pose off only by a spin about y is perfect for a can and a hidden-handle mug, and
    wrong for a camera and a mug with a visible handle."""
    pose = build("pose", "rot6d")
    batch = _batch(["can", "mug", "camera", "mug"], handle=[True, False, True, True])
    spin = rot.rotation_about_y(torch.full((4,), 1.0))
    R_off = batch["R"] @ spin
    centroid = batch["points"].mean(1)
    x = pose.encode(R_off, batch["t"], centroid)[:, None]
    sym = symmetric_for(batch)
    assert sym.tolist() == [True, True, False, False]
    rot_err, trans_err = vector_pose_errors(pose, x, centroid, batch["R"], batch["t"], sym)
    assert rot_err[0, 0] < 1e-3 and rot_err[1, 0] < 1e-3
    assert rot_err[2, 0] == pytest.approx(math.degrees(1.0), abs=1e-3)
    assert rot_err[3, 0] == pytest.approx(math.degrees(1.0), abs=1e-3)
    assert (trans_err < 1e-4).all()


def test_update_mechanics_and_first_ratio_is_one(tmp_path):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(
        str(path), exploration="every_step", rollouts_per_object=3, rollout_steps=4, minibatch_size=16, ppo_epochs=2,
        critic_warmup_updates=1, target_kl=0.0,
    )
    batch = _batch(["camera", "laptop", "bowl", "mug"])
    before, critic_before, enc_before = _params(ppo.net.velocity), _params(ppo.net.critic), _params(ppo.net.encoder)
    warm = ppo.ppo_update(batch)  # every_step reads the critic: it learns alone first
    assert warm["actor_active"] == 0.0 and "ratio_mean" not in warm
    assert _same(before, ppo.net.velocity) and not _same(critic_before, ppo.net.critic)
    stats = ppo.ppo_update(batch)
    assert stats["actor_active"] == 1.0 and stats["early_stop"] == 0.0 and int(ppo.updates) == 2
    for key in ("reward_rot", "reward_trans", "ratio_mean", "clip_frac", "approx_kl", "value_loss", "explained_var_rot"):
        assert key in stats
        assert math.isfinite(stats[key]) or key.startswith("explained")  # NaN for a constant target
    assert not _same(before, ppo.net.velocity)
    # without train_encoder the encoder stays the stage-1 one
    assert _same(enc_before, ppo.net.encoder)


def test_group_advantages_centre_each_group():
    returns = torch.tensor([[1.0, 3.0, 10.0, 10.0], [0.0, 4.0, 2.0, 8.0]])
    adv = group_advantages(returns, 2)
    assert torch.allclose(adv, torch.tensor([[-1.0, 1.0, 0.0, 0.0], [-2.0, 2.0, -3.0, 3.0]]))


def _recording_simulate(monkeypatch):
    """Record every :func:`simulate` call of the exploration strategies: its kwargs and result."""
    calls = []
    original = exploration_mod.simulate

    def recording(model, batch, x, settings, **kwargs):
        out = original(model, batch, x, settings, **kwargs)
        calls.append({"x0": x, **kwargs, "out": out})
        return out

    monkeypatch.setattr(exploration_mod, "simulate", recording)
    return calls


def test_one_step_rollouts_share_their_group_path_up_to_the_one_noisy_step(tmp_path, monkeypatch):
    _, path = _tiny_fm(tmp_path)
    k, g, h = 3, 2, 5
    ppo = PPOModule.from_fm_checkpoint(str(path), exploration="one_step", rollouts_per_object=k,
                                       groups_per_object=g, rollout_steps=h)
    batch = _batch(["camera", "laptop"])
    calls = _recording_simulate(monkeypatch)
    roll = ppo.exploration.rollout(ppo.net, batch, ppo.settings, generator=torch.Generator().manual_seed(0))
    assert len(calls) == 1
    sim, noisy_step = calls[0]["out"], calls[0]["noisy_step"]
    assert sim["x"].shape == (2, g * k, h, ppo.net.pose.dim) and noisy_step.shape == (2, g * k)
    cond = ppo.net.velocity.condition(ppo.net.encoder(batch["points"]))
    for i in range(2):
        for j in range(g):
            members = slice(j * k, (j + 1) * k)
            step = int(noisy_step[i, j * k])
            assert (noisy_step[i, members] == step).all()
            x = sim["x"][i, members]  # (K', H, D)
            # identical states up to and including the noisy step, different after it
            assert torch.equal(x[:, : step + 1], x[:1, : step + 1].expand(k, -1, -1))
            if step + 1 < h:
                assert not torch.allclose(x[0, step + 1], x[1, step + 1])
            # the action is the policy mean at every other step
            for s in range(h):
                mu = ppo.net.velocity.velocity(x[:, s], s / h, cond[i : i + 1])
                noisy = not torch.allclose(sim["a"][i, members, s], mu, atol=1e-5)
                assert noisy == (s == step)
    # the actor's transitions are the noisy steps, one per trajectory
    bi, ki = torch.arange(2)[:, None], torch.arange(g * k)[None, :]
    assert torch.equal(roll.actor["x"], sim["x"][bi, ki, noisy_step].reshape(2 * g * k, -1))
    assert torch.equal(roll.actor["a"], sim["a"][bi, ki, noisy_step].reshape(2 * g * k, -1))
    assert torch.allclose(roll.actor["t"], (noisy_step.float() / h).reshape(-1))


def test_one_step_update_trains_the_actor_on_the_noisy_steps(tmp_path, monkeypatch):
    _, path = _tiny_fm(tmp_path)
    # the critic warm-up does not hold back one_step's actor: its advantages do not use the critic
    ppo = PPOModule.from_fm_checkpoint(str(path), exploration="one_step", rollouts_per_object=4,
                                       groups_per_object=2, rollout_steps=4, minibatch_size=8, ppo_epochs=2,
                                       critic_warmup_updates=5, target_kl=0.0)
    rollouts, steps = [], []
    train_actor, actor_step = ppo.train_actor, ppo._actor_step

    def recording_train(rollout, *args):
        rollouts.append(rollout)
        return train_actor(rollout, *args)

    def recording_step(data, idx, feature, points, first, *args):
        steps.append((len(idx), first))
        return actor_step(data, idx, feature, points, first, *args)

    monkeypatch.setattr(ppo, "train_actor", recording_train)
    monkeypatch.setattr(ppo, "_actor_step", recording_step)
    before, critic_before = _params(ppo.net.velocity), _params(ppo.net.critic)
    batch = _batch(["camera", "laptop", "bowl"])
    stats = ppo.ppo_update(batch)  # asserts ratio = 1 on the first minibatch
    assert stats["actor_active"] == 1.0 and abs(stats["ratio_mean"] - 1) < 0.5
    assert not _same(before, ppo.net.velocity) and not _same(critic_before, ppo.net.critic)
    # 3 objects x 2 groups x 4 trajectories = 24 transitions; minibatches of 8; 2 epochs
    assert steps == [(8, True)] + [(8, False)] * 5
    # the actor learned from the noisy steps only: one per trajectory, each action off the
    # (stage-1) policy mean at its state, with its log-probability under it and group-centred advantages
    data = rollouts[0].actor
    assert data["x"].shape[0] == 3 * 2 * 4 and data["logp"].shape == (24,) and data["adv"].shape == (24,)
    stage1, _ = load_pose_model(path)
    with torch.no_grad():
        cond = stage1.velocity.condition(stage1.encoder(batch["points"]))[data["obj"]]
        mu = stage1.velocity.velocity(data["x"], data["t"], cond)
    assert ((data["a"] - mu).abs().amax(-1) > 1e-3).all()
    assert torch.allclose(data["logp"], gaussian_log_prob(data["a"], mu, ppo.settings.sigma), atol=1e-5)
    assert torch.allclose(data["adv"].view(3, 2, 4).sum(-1), torch.zeros(3, 2), atol=1e-5)
    with pytest.raises(ValueError, match="rollouts_per_object >= 2"):
        PPOModule.from_fm_checkpoint(str(path), exploration="one_step", rollouts_per_object=1)
    unknown = "no exploration named 'sometimes'; available explorations: every_step, one_step"
    with pytest.raises(UserError, match=unknown):
        PPOModule.from_fm_checkpoint(str(path), exploration="sometimes")


def test_sgd_actor_takes_plain_gradient_steps(tmp_path):
    _, path = _tiny_fm(tmp_path)
    settings_ = dict(rollouts_per_object=2, groups_per_object=2, rollout_steps=3, ppo_epochs=1, minibatch_size=0,
                     target_kl=0.0, actor_clip_grad_norm=0.0, sigma=1.0)
    ppo = PPOModule.from_fm_checkpoint(str(path), actor_optimizer="sgd", actor_lr=0.5, **settings_)
    actor_opt, critic_opt = ppo.configure_optimizers()
    assert type(actor_opt) is torch.optim.SGD and type(critic_opt) is torch.optim.Adam
    actor_opt, _ = ppo._optimizers()
    grads = []  # the actor's gradient, as its one step uses it
    actor_opt.register_step_pre_hook(
        lambda opt, args, kwargs: grads.append([p.grad.detach().clone() for p in ppo.net.velocity.parameters()]))
    before = _params(ppo.net.velocity)
    ppo.ppo_update(_batch(["camera", "laptop", "mug"]))
    assert len(grads) == 1  # minibatch_size=0: every transition in one minibatch; one epoch: one step
    for b, g, p in zip(before, grads[0], ppo.net.velocity.parameters()):
        assert torch.allclose(p, b - 0.5 * g, atol=1e-6)
    assert any(g.abs().max() > 0 for g in grads[0])
    with pytest.raises(ValueError, match=r"ppo\.actor_optimizer must be one of adam, sgd, got 'lbfgs'"):
        PPOModule.from_fm_checkpoint(str(path), actor_optimizer="lbfgs")
    with pytest.raises(ValueError, match=r"ppo\.minibatch_size must be >= 0"):
        PPOModule.from_fm_checkpoint(str(path), minibatch_size=-1)


@pytest.mark.parametrize("key, value", [("actor_optimizer", "adam"), ("critic_points", 0), ("train_encoder", True)])
def test_resuming_with_other_weight_shaping_settings_is_a_clear_error(tmp_path, key, value):
    _, path = _tiny_fm(tmp_path)
    run = PPOModule.from_fm_checkpoint(str(path), **{key: value})
    ckpt = _save(run, tmp_path / "run.ckpt")
    resumed = PPOModule.from_fm_checkpoint(str(path))  # today's defaults
    assert getattr(resumed.settings, key) != value
    with pytest.raises(UserError, match=rf"stage.resume: the run was trained with ppo\.{key}={value}"):
        resumed.on_load_checkpoint(dict(ckpt))
    # the checkpoint itself loads with its own settings, and its weights
    loaded = PPOModule.load_from_checkpoint(str(tmp_path / "run.ckpt"), map_location="cpu")
    assert getattr(loaded.settings, key) == value
    for k, v in run.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k


@pytest.mark.parametrize("exploration", ["one_step", "every_step"])
def test_ratio_assertion_catches_a_mismatched_recomputation(tmp_path, monkeypatch, exploration):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), exploration=exploration, rollouts_per_object=2, rollout_steps=3,
                                       critic_warmup_updates=0)
    original = ppo.exploration.rollout

    def shifted(model, batch, settings, generator=None):
        out = original(model, batch, settings, generator)
        out.actor["logp"] = out.actor["logp"] - 0.1  # as if the rollout had used other inputs
        return out

    monkeypatch.setattr(ppo.exploration, "rollout", shifted)
    with pytest.raises(AssertionError, match="ratio on the first minibatch is not 1"):
        ppo.ppo_update(_batch(["camera", "laptop"]))


@pytest.mark.parametrize("exploration", ["one_step", "every_step"])
def test_exploding_ratio_stops_with_a_clear_message(tmp_path, exploration):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), exploration=exploration, rollouts_per_object=2, rollout_steps=3,
                                       critic_warmup_updates=0, minibatch_size=2, max_ratio=1.5, ppo_epochs=3,
                                       target_kl=0.0, actor_lr=10.0, actor_clip_grad_norm=0.0)
    with pytest.raises(FloatingPointError, match="ratio exploded|not finite"):
        ppo.ppo_update(_batch(["camera", "laptop"]))


def test_value_guided_estimate_and_candidates(tmp_path):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path))
    batch = _batch(["camera", "bowl", "mug"])

    def gen():
        return torch.Generator().manual_seed(2)

    out = ppo.net.estimate(batch, {"num_candidates": 6, "steps": 3, "refine": 0}, return_candidates=True, generator=gen())
    assert out["R"].shape == (3, 3, 3) and out["t"].shape == (3, 3)
    assert out["candidates_v_rot"].shape == (3, 6) and out["candidates_R"].shape == (3, 6, 3, 3)
    # the candidates' values are the critic's at s_{H-1}, as sample(score=True) returns them (one pass)
    scored = ppo.net.sample(batch["points"], 6, 3, score=True, generator=gen())
    assert torch.equal(out["candidates_v_rot"], scored["v_rot"]) and torch.equal(out["candidates_R"], scored["R"])
    for ranker in ("value", "none", "random", "oracle", "auto"):
        o = ppo.net.estimate(batch, {"num_candidates": 6, "steps": 3, "ranker": ranker})
        assert torch.allclose(torch.linalg.det(o["R"]), torch.ones(3), atol=1e-4)
    # auto ranks by the critic when the model has one (Markley: the mean of what was kept shows
    # the ranking; the default mode of 6 untrained candidates may pick the same subset either way)
    auto = ppo.net.estimate(batch, {"num_candidates": 6, "steps": 3, "ranker": "auto", "aggregator": "markley"}, generator=gen())
    value = ppo.net.estimate(batch, {"num_candidates": 6, "steps": 3, "ranker": "value", "aggregator": "markley"}, generator=gen())
    every = ppo.net.estimate(batch, {"num_candidates": 6, "steps": 3, "ranker": "none", "aggregator": "markley"}, generator=gen())
    assert torch.equal(auto["R"], value["R"]) and not torch.allclose(auto["R"], every["R"], atol=1e-6)


def test_policy_mean_is_deterministic_given_the_noise(tmp_path):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path))
    batch = _batch(["camera", "laptop"])
    a = ppo.net.estimate(batch, {"num_candidates": 4, "steps": 3}, generator=torch.Generator().manual_seed(1))
    b = ppo.net.estimate(batch, {"num_candidates": 4, "steps": 3}, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a["R"], b["R"]) and torch.equal(a["t"], b["t"])


def _fast_cfg(tmp_path, name, *overrides):
    from omegaconf import OmegaConf

    from rfmpose.cli import compose_config

    cfg = compose_config("fit", ["debug=fast", "sampling.num_candidates=3", "sampling.steps=2",
                                 "encoder.widths=[16,32]", *overrides])
    cfg.data = OmegaConf.create({"name": "fake", "num_points": 64, "batch_size": 4, "train_size": 16, "val_size": 8})
    cfg.run_dir = str(tmp_path / name)
    return cfg


def test_fit_stage_ppo_debug_fast_from_an_fm_checkpoint(tmp_path, capsys, tool):
    from rfmpose.inference.loading import load_estimator
    from rfmpose.tasks import fit

    assert fit.run(_fast_cfg(tmp_path, "fm")) == 0
    fm_ckpt = tmp_path / "fm" / "checkpoints" / "last.ckpt"
    cfg = _fast_cfg(tmp_path, "ppo", "stage=ppo", f"init_from={fm_ckpt}", "ppo.critic_warmup_updates=1",
                    "ppo.rollouts_per_object=2")
    assert fit.run(cfg) == 0
    out = capsys.readouterr().out
    last = tmp_path / "ppo" / "checkpoints" / "last.ckpt"
    assert f"checkpoint: {last}" in out and "val/5deg2cm" in out
    ckpt = torch.load(last, weights_only=True)
    assert ckpt["rfmpose"]["stage"] == "ppo" and ckpt["rfmpose"]["format"] == 2
    assert ckpt["rfmpose"]["model"] == ckpt["hyper_parameters"]["model"]
    assert set(ckpt["hyper_parameters"]) == {"model", "ppo", "validation", "num_points"}
    assert ckpt["hyper_parameters"]["ppo"]["rollouts_per_object"] == 2
    assert any(k.startswith("net.critic.") for k in ckpt["state_dict"])
    assert any(k.startswith("net.velocity.") for k in ckpt["state_dict"])
    assert not any(k.startswith(("critic.", "reference.", "policy_ema.")) for k in ckpt["state_dict"])
    # loads without Hydra or the FM file, and ranks by value by default
    loaded = PPOModule.load_from_checkpoint(str(last), map_location="cpu")
    assert loaded.settings.rollouts_per_object == 2
    est = load_estimator(str(last), cfg=cfg)
    assert est.stage == "ppo" and est.model.critic is not None
    for key, value in loaded.net.state_dict().items():
        assert torch.equal(est.model.state_dict()[key], value), key
    from rfmpose.testing.contracts import fake_object_batch

    res = est.estimate_samples(fake_object_batch(2, 64))
    assert res["R"].shape == (2, 3, 3)
    csv = (tmp_path / "ppo" / "csv" / "metrics.csv").read_text()
    for key in ("train/reward_rot", "train/reward_trans", "train/value_loss", "train/explained_var_rot"):
        assert key in csv
    # what tools/plot_ppo_curves.py plots: rewards and validation against PPO updates
    curves = tool("plot_ppo_curves").read_curves(tmp_path / "ppo")
    assert curves["train/reward_rot"][0][-1] == float(loaded.updates)
    assert curves["val/5deg2cm"][0] == [float(loaded.updates)]


def test_fit_stage_ppo_needs_init_from(tmp_path):
    from rfmpose.tasks import fit

    with pytest.raises(UserError, match="init_from"):
        fit.run(_fast_cfg(tmp_path, "ppo", "stage=ppo"))


def test_a_stage_1_preset_with_stage_ppo_is_a_one_line_error_before_training(tmp_path, capsys):
    from rfmpose.cli import main

    run = tmp_path / "run"
    code = main(["fit", "stage=ppo", "experiment=real275", f"init_from={tmp_path / 'fm.ckpt'}", f"run_dir={run}",
                 f"data.root={tmp_path / 'nocs'}"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("rfmpose fit: error: experiment=real275 is a stage=fm preset, this run is stage=ppo")
    assert err.count("\n") == 1 and err.endswith("\n")
    # refused before training: no checkpoint, no logs (only the composed config the CLI saves first)
    assert not (run / "checkpoints").exists()
    assert not list(run.rglob("*.ckpt")) and not (run / "csv").exists() and not (run / "tb").exists()
    assert not run.exists()  # refused before the run folder was made


def test_untrained_policy_samples_exactly_what_the_flow_samples(tmp_path):
    """Before any update the policy mean is the stage-1 sampler: same candidates, same pose."""
    fm, path = _tiny_fm(tmp_path)
    with torch.no_grad():
        for p in fm.ema_net.parameters():  # non-zero heads, so the flow actually moves
            p.add_(0.05 * torch.randn_like(p))
    _save(fm, path)
    ppo = PPOModule.from_fm_checkpoint(str(path))
    batch = _batch(["camera", "laptop", "mug"])
    a = fm.inference_net.estimate(batch, {"num_candidates": 5, "steps": 4, "ranker": "none", "aggregator": "markley"}, generator=torch.Generator().manual_seed(3))
    b = ppo.net.estimate(batch, {"num_candidates": 5, "steps": 4, "ranker": "none", "aggregator": "markley"}, generator=torch.Generator().manual_seed(3))
    assert torch.allclose(a["R"], b["R"], atol=1e-5) and torch.allclose(a["t"], b["t"], atol=1e-6)


def test_oracle_ranker_is_refused_outside_evaluation(tmp_path):
    from rfmpose.inference.pipeline import build_ranker

    with pytest.raises(UserError, match="reads ground truth"):
        FlowMatchingModule({"encoder": {"name": "pointnet"}}, validation={"ranker": "oracle"})
    _, path = _tiny_fm(tmp_path)
    with pytest.raises(UserError, match="reads ground truth"):
        PPOModule.from_fm_checkpoint(str(path), validation={"ranker": "oracle"})
    with pytest.raises(UserError, match="not for prediction"):
        build_ranker("oracle", purpose="prediction")
    assert build_ranker("oracle").ranks_by == "ground_truth"  # rfmpose eval's ablations may use it


def test_critic_reads_the_cloud_in_each_states_frame(tmp_path, monkeypatch):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), critic_points=8)
    net = ppo.net
    batch = _batch(["camera", "mug"], n=40)
    points = batch["points"]
    picked = net.critic.select_points(points)
    # an even, deterministic stride through the cloud
    assert picked.shape == (2, 8, 3) and torch.equal(picked, points[:, ::5])
    seen = {}
    original = net.critic.forward

    def forward(x, t, cond, local_points=None):
        seen["local"] = local_points
        return original(x, t, cond, local_points)

    monkeypatch.setattr(net.critic, "forward", forward)
    centroid = points.mean(1)
    x = net.pose.encode(batch["R"], batch["t"], centroid)[:, None].repeat(1, 3, 1)  # 3 candidates at the truth
    ctx = net.critic_context(net.encoder(points), points)
    values = net.critic_values(x, 0.5, ctx)
    assert values.shape == (2, 3, 2)
    scale = (points - centroid[:, None]).norm(dim=-1).mean(1)
    expected = torch.einsum("bji,bnj->bni", batch["R"], picked - batch["t"][:, None]) / scale[:, None, None]
    assert torch.allclose(seen["local"], expected.repeat_interleave(3, 0), atol=1e-5)
    # the flat form, with object indices, gives the same values
    flat = net.critic_values(x.reshape(6, -1), torch.full((6,), 0.5), ctx, obj=torch.arange(2).repeat_interleave(3))
    assert torch.allclose(flat.view(2, 3, 2), values, atol=1e-6)
    # the same states and global feature with another cloud: only the points branch can see it
    turned = dict(ctx, points=torch.einsum("ij,bnj->bni", rot.rotation_about_y(torch.tensor(1.0)), picked - centroid[:, None])
                  + centroid[:, None])
    assert not torch.allclose(net.critic_values(x, 0.5, turned), values)
    with pytest.raises(ValueError, match="need obj"):
        net.critic_values(x.reshape(6, -1), 0.5, ctx)
    with pytest.raises(ValueError, match=r"ppo\.critic_points must be >= 0"):
        PPOModule.from_fm_checkpoint(str(path), critic_points=-1)


def _recording_critic_fits(monkeypatch, model):
    """Record ``(states, set of times)`` of every critic minibatch (the calls with object indices)."""
    steps = []
    original = model.critic_values

    def counted(x, t, ctx, obj=None):
        if obj is not None:
            steps.append((x.shape[0], set(torch.as_tensor(t).tolist())))
        return original(x, t, ctx, obj=obj)

    monkeypatch.setattr(model, "critic_values", counted)
    return steps


def test_critic_learns_the_ranked_states_in_its_own_passes(tmp_path, monkeypatch):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), rollouts_per_object=2, groups_per_object=2, rollout_steps=3,
                                       critic_points=4, critic_epochs=3, critic_minibatch_size=3, target_kl=0.0)
    batch = _batch(["camera", "laptop", "bowl", "mug"])
    roll = ppo.exploration.rollout(ppo.net, batch, ppo.settings, generator=torch.Generator().manual_seed(0))
    # one_step: the critic learns the states s_{H-1} it ranks candidates at, one per trajectory
    assert roll.critic["x"].shape == (16, 9) and torch.allclose(roll.critic["t"], torch.full((16,), 2 / 3))
    assert torch.isfinite(roll.old_values).all()
    steps = _recording_critic_fits(monkeypatch, ppo.net)
    before = _params(ppo.net.critic)
    stats = ppo.ppo_update(batch)
    # 4 objects x 4 trajectories = 16 last states; minibatches of 3: 6 steps a pass, 3 passes
    assert [n for n, _ in steps] == [3, 3, 3, 3, 3, 1] * 3
    assert all(t == pytest.approx(2 / 3) for _, ts in steps for t in ts)
    assert all(not torch.equal(a, b) for a, b in zip(before, ppo.net.critic.parameters()))
    assert math.isfinite(stats["value_loss"]) and math.isfinite(stats["explained_var_rot"])
    # the paper's form: every state, in passes of their own too (minibatch 0: all at once)
    paper = PPOModule.from_fm_checkpoint(str(path), exploration="every_step", rollouts_per_object=2, rollout_steps=3,
                                         critic_points=0, critic_epochs=2, critic_minibatch_size=0,
                                         critic_warmup_updates=0, target_kl=0.0)
    roll = paper.exploration.rollout(paper.net, batch, paper.settings)
    assert roll.critic["x"].shape == (24, 9)
    assert torch.allclose(torch.unique(roll.critic["t"]), torch.tensor([0.0, 1 / 3, 2 / 3]))
    assert torch.isfinite(roll.old_values).all()
    steps = _recording_critic_fits(monkeypatch, paper.net)
    paper.ppo_update(batch)
    assert [n for n, _ in steps] == [4 * 2 * 3] * 2  # all 24 states, once per pass


def test_minibatches_cover_every_index_once_per_epoch_and_mark_the_first():
    torch.manual_seed(0)
    out = list(minibatches(10, 3, 3))
    assert [len(idx) for _, idx in out] == [3, 3, 3, 1] * 3
    assert [first for first, _ in out] == [True] + [False] * 11
    for epoch in range(3):
        seen = torch.cat([idx for _, idx in out[4 * epoch : 4 * epoch + 4]])
        assert sorted(seen.tolist()) == list(range(10))
    # shuffled: the passes do not all visit the indices in the same order
    orders = [torch.cat([idx for _, idx in out[4 * e : 4 * e + 4]]).tolist() for e in range(3)]
    assert orders != [list(range(10))] * 3 and len({tuple(o) for o in orders}) > 1
    # size 0: every index in one minibatch per epoch
    whole = list(minibatches(7, 0, 2))
    assert [(first, sorted(idx.tolist())) for first, idx in whole] == [(True, list(range(7))), (False, list(range(7)))]


def _tiny_policy(seed=0, critic_points=4):
    torch.manual_seed(seed)
    model = PoseModel(encoder=TINY_ENCODER, velocity=TINY_VELOCITY,
                      critic={"hidden_dim": 16, "num_points": critic_points})
    with torch.no_grad():
        for layer in model.velocity.out:
            layer.weight.normal_(0.0, 0.05)
    return model.eval()


def test_one_step_exploration_returns_a_rollout_whose_critic_targets_are_the_last_rewards(monkeypatch):
    model, batch = _tiny_policy(), _batch(["camera", "laptop", "mug"])
    s = PPOSettings(rollouts_per_object=3, groups_per_object=2, rollout_steps=4, sigma=0.3)
    b, k, h, d = 3, 6, 4, model.pose.dim
    calls = _recording_simulate(monkeypatch)
    roll = build("exploration", "one_step").rollout(model, batch, s, generator=torch.Generator().manual_seed(0))
    assert isinstance(roll, Rollout) and not build("exploration", "one_step").advantages_read_critic
    m = b * k
    shapes = {key: tuple(v.shape) for key, v in roll.actor.items()}
    assert shapes == {"obj": (m,), "x": (m, d), "t": (m,), "a": (m, d), "logp": (m,), "adv": (m,)}
    shapes = {key: tuple(v.shape) for key, v in roll.critic.items()}
    assert shapes == {"obj": (m,), "x": (m, d), "t": (m,), "target": (m, 2)}
    assert roll.old_values.shape == (m, 2) and roll.feature.shape == (b, model.encoder.feature_dim)
    assert torch.equal(roll.actor["obj"], torch.arange(b).repeat_interleave(k))
    assert {"reward_rot", "reward_trans", "final_rot_err_deg", "final_trans_err_cm"} <= set(roll.stats)
    # the critic's states are s_{H-1}; its values there are the ones stored
    sim = calls[0]["out"]
    assert torch.equal(roll.critic["x"], sim["x"][:, :, -1].reshape(m, d))
    assert torch.allclose(roll.critic["t"], torch.full((m,), (h - 1) / h))
    ctx = model.critic_context(model.encoder(batch["points"]), batch["points"])
    with torch.no_grad():
        values = model.critic_values(roll.critic["x"], roll.critic["t"], ctx, obj=roll.critic["obj"])
    assert torch.allclose(roll.old_values, values, atol=1e-6)
    # value_target=return: the target of s_{H-1} is its return, the reward of the final pose
    final = sim["x"][:, :, -1] + sim["a"][:, :, -1] / h
    rot_err, trans_err = vector_pose_errors(model.pose, final, batch["points"].mean(1), batch["R"], batch["t"],
                                     symmetric_for(batch))
    r_rot, r_trans = step_rewards(rot_err, trans_err, s.tau_rot_deg, s.tau_trans_cm, s.reward_bonus)
    assert torch.allclose(roll.critic["target"], torch.stack([r_rot, r_trans], -1).reshape(m, 2), atol=1e-5)
    # value_target=advantage: the return minus the stored value
    calls.clear()
    paper = PPOSettings(**{**vars(s), "value_target": "advantage"})
    adv_roll = build("exploration", "one_step").rollout(model, batch, paper, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(adv_roll.critic["target"], roll.critic["target"] - roll.old_values, atol=1e-5)


def test_every_step_exploration_returns_every_transition_with_gae(monkeypatch):
    model, batch = _tiny_policy(1, critic_points=0), _batch(["camera", "laptop"])
    s = PPOSettings(exploration="every_step", rollouts_per_object=3, rollout_steps=4, gae_lambda=0.9)
    b, k, h, d = 2, 3, 4, model.pose.dim
    calls = _recording_simulate(monkeypatch)
    strategy = build("exploration", "every_step")
    roll = strategy.rollout(model, batch, s, generator=torch.Generator().manual_seed(0))
    assert isinstance(roll, Rollout) and strategy.advantages_read_critic
    m = b * k * h
    shapes = {key: tuple(v.shape) for key, v in roll.actor.items()}
    assert shapes == {"obj": (m,), "x": (m, d), "t": (m,), "a": (m, d), "logp": (m,), "adv": (m,)}
    shapes = {key: tuple(v.shape) for key, v in roll.critic.items()}
    assert shapes == {"obj": (m,), "x": (m, d), "t": (m,), "target": (m, 2)}
    assert roll.old_values.shape == (m, 2) and roll.feature.shape == (b, model.encoder.feature_dim)
    sim = calls[0]["out"]
    assert calls[0]["every_value"] and calls[0].get("noisy_step") is None
    # every action drawn: none is the policy mean
    cond = model.velocity.condition(model.encoder(batch["points"]))
    with torch.no_grad():
        mu = model.velocity.velocity(roll.actor["x"], roll.actor["t"], cond[roll.actor["obj"]])
    assert ((roll.actor["a"] - mu).abs().amax(-1) > 1e-3).all()
    assert torch.allclose(roll.actor["logp"], gaussian_log_prob(roll.actor["a"], mu, s.sigma), atol=1e-5)
    # per-head GAE: the joint advantage for the actor, the returns for the critic
    values = sim["values"]
    adv_rot, ret_rot = gae(sim["r_rot"], values[..., 0], s.gae_lambda)
    adv_trans, ret_trans = gae(sim["r_trans"], values[..., 1], s.gae_lambda)
    assert torch.allclose(roll.actor["adv"], (0.5 * (adv_rot + adv_trans)).reshape(m), atol=1e-6)
    assert torch.allclose(roll.critic["target"], torch.stack([ret_rot, ret_trans], -1).reshape(m, 2), atol=1e-6)
    assert torch.allclose(roll.critic["t"].view(b, k, h), torch.arange(h).float().div(h).expand(b, k, h))


def test_sigma_start_draws_wider_actions_early_and_the_actor_recomputes_their_log_probs():
    model, batch = _tiny_policy(1, critic_points=0), _batch(["camera", "laptop"])
    s = PPOSettings(exploration="every_step", rollouts_per_object=64, rollout_steps=4, sigma=0.1, sigma_start=2.0)
    assert action_sigma(s, 0.0) == pytest.approx(2.0) and action_sigma(s, 0.75) == pytest.approx(0.575)
    assert action_sigma(PPOSettings(sigma=0.3), 0.5) == 0.3
    roll = build("exploration", "every_step").rollout(model, batch, s, generator=torch.Generator().manual_seed(0))
    cond = model.velocity.condition(model.encoder(batch["points"]))
    with torch.no_grad():
        mu = model.velocity.velocity(roll.actor["x"], roll.actor["t"], cond[roll.actor["obj"]])
    dev = (roll.actor["a"] - mu).std(-1)
    for t, sigma in ((0.0, 2.0), (0.75, 0.575)):
        assert float(dev[roll.actor["t"] == t].mean()) == pytest.approx(sigma, rel=0.1)
    sig = action_sigma(s, roll.actor["t"])
    assert torch.allclose(roll.actor["logp"], gaussian_log_prob(roll.actor["a"], mu, sig), atol=1e-5)
    assert not torch.allclose(roll.actor["logp"], gaussian_log_prob(roll.actor["a"], mu, s.sigma), atol=1e-2)


@pytest.mark.parametrize("key, value, message", [
    ("sigma", 0.0, "ppo.sigma must be > 0"),
    ("sigma_start", 0.0, "ppo.sigma_start must be > 0 or null"),
    ("value_target", "paper", "ppo.value_target must be one of return, advantage"),
    ("actor_optimizer", "lbfgs", "ppo.actor_optimizer must be one of adam, sgd"),
    ("rollout_steps", 0, "ppo.rollout_steps must be >= 1"),
    ("critic_epochs", 0, "ppo.critic_epochs must be >= 1"),
    ("critic_minibatch_size", -1, "ppo.critic_minibatch_size must be >= 0"),
    ("target_kl", -0.1, "ppo.target_kl must be >= 0"),
    ("rollouts_per_object", 0, "ppo.rollouts_per_object must be >= 1"),
])
def test_ppo_settings_refuse_a_bad_value_naming_it(key, value, message):
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        PPOSettings(**{key: value})
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        settings(PPOSettings, {key: value}, "ppo")


def test_each_exploration_strategy_checks_the_settings_it_needs(tmp_path):
    one = PPOSettings(rollouts_per_object=1)  # valid settings, but no group baseline for one_step
    with pytest.raises(ValueError, match=r"ppo\.exploration=one_step needs ppo\.rollouts_per_object >= 2 "
                                         r"\(a group baseline\), got 1"):
        build("exploration", "one_step").check(one)
    build("exploration", "every_step").check(one)  # every_step has no groups
    build("exploration", "one_step").check(PPOSettings(rollouts_per_object=2))
    _, path = _tiny_fm(tmp_path)
    with pytest.raises(ValueError, match=r"ppo\.rollouts_per_object >= 2"):
        PPOModule.from_fm_checkpoint(str(path), rollouts_per_object=1)
    assert PPOModule.from_fm_checkpoint(str(path), exploration="every_step", rollouts_per_object=1).settings \
        .rollouts_per_object == 1


def test_ppo_settings_refuse_unknown_and_retired_keys():
    with pytest.raises(ValueError, match=r"unknown setting ppo\.nope; known: "):
        settings(PPOSettings, {"nope": 1}, "ppo")
    for retired in ("anchor_coef", "policy_ema_decay", "fm_coef", "advantage", "reward_steps", "actor_return",
                    "critic_states", "value_coef"):
        with pytest.raises(ValueError, match=rf"unknown setting ppo\.{retired}"):
            settings(PPOSettings, {retired: 1}, "ppo")
    s = settings(PPOSettings, {"sigma": 0.3, "exploration": "every_step", "rollouts_per_object": 1}, "ppo")
    assert (s.sigma, s.exploration, s.rollouts_per_object, s.clip_range) == (0.3, "every_step", 1, 0.1)
    assert settings(PPOSettings, s, "ppo") is s


def test_an_old_layout_fm_checkpoint_starts_the_policy_from_its_moving_average(tmp_path):
    old = fakes.old_fm_checkpoint(tmp_path / "old_fm.ckpt", encoder=TINY_ENCODER, velocity=TINY_VELOCITY)
    ppo = PPOModule.from_fm_checkpoint(str(tmp_path / "old_fm.ckpt"), rollouts_per_object=2, rollout_steps=3)
    for name in ("encoder", "velocity"):
        for key, value in old["ema_net"][name].state_dict().items():
            assert torch.equal(getattr(ppo.net, name).state_dict()[key], value), f"{name}.{key}"


def _old_inference(nets, critic, points, k, h, generator):
    """What the old ``PPOModule.sample_with_values`` computed from its networks: the policy mean
    from the prior, Euler steps, the critic at ``s_{H-1}`` reading the cloud in each state's frame."""
    pose = build("pose", "rot6d")
    feature = nets["encoder"](points)
    cond, centroid = nets["velocity"].condition(feature), points.mean(1)
    x = torch.randn(points.shape[0], k, pose.dim, generator=generator)
    for step in range(h):
        last, x = x, x + nets["velocity"].velocity(x, step / h, cond) / h
    flat, obj = last.reshape(-1, pose.dim), torch.arange(points.shape[0]).repeat_interleave(k)
    local = None
    if critic.num_points:
        picked, scale = critic.select_points(points), (points - centroid[:, None]).norm(dim=-1).mean(1)
        R, t = pose.decode(flat, centroid[obj])
        local = torch.einsum("mji,mnj->mni", R, picked[obj] - t[:, None]) / scale[obj, None, None]
    values = critic(flat, (h - 1) / h, critic.condition(feature)[obj], local).view(points.shape[0], k, 2)
    return x, values


@pytest.mark.parametrize("variant", ["point_critic", "papers_critic", "policy_ema", "train_encoder"])
@torch.no_grad()
def test_an_old_layout_ppo_checkpoint_loads_what_its_weights_define(tmp_path, variant):
    """A stage-2 checkpoint of the code before the model/recipe split: flat hyper-parameters, the
    critic under ``critic.*``, the frozen stage-1 networks under ``reference.*`` and, with
    ``policy_ema_decay``, the average inference ran under ``policy_ema.*``. ``papers_critic``: one
    from before the point-reading critic (no ``critic_points``)."""
    size_head = {"name": "mlp", "hidden_dim": 16} if variant == "train_encoder" else None
    fm_hp = {**fakes.OLD_FM_HPARAMS, "encoder": TINY_ENCODER, "velocity": TINY_VELOCITY, "size_head": size_head,
             "num_points": 64}
    ppo = {"critic_hidden_dim": 16, "critic_points": 8, "policy_ema_decay": 0.5 if variant == "policy_ema" else 0.0,
           "train_encoder": variant == "train_encoder"}
    path = tmp_path / "old_ppo.ckpt"
    old = fakes.old_ppo_checkpoint(path, fm_hp, policy_ema=variant == "policy_ema",
                                   point_critic=variant != "papers_critic", **ppo)
    model, info = load_pose_model(path)
    assert info["stage"] == "ppo" and info["num_points"] == 64
    points_read = 0 if variant == "papers_critic" else 8
    assert model.spec["critic"] == {"hidden_dim": 16, "num_points": points_read}
    assert model.critic.num_points == points_read and model.spec["integrator"] == "euler"
    # each weight is the one inference ran: the policy (or its average), the critic and, for the
    # size head under train_encoder, the frozen stage-1 encoder
    policy = old["policy_ema"] if variant == "policy_ema" else old["net"]
    state = model.state_dict()
    expected = {**policy.state_dict(), **{f"critic.{k}": v for k, v in old["critic"].state_dict().items()}}
    if variant == "train_encoder":
        expected.update({f"size_encoder.{k}": v for k, v in old["reference"]["encoder"].state_dict().items()})
    assert set(state) == set(expected)
    for key, value in expected.items():
        assert torch.equal(state[key], value), key
    # ... so it samples and scores what the old code did
    points = _batch(["camera", "laptop"])["points"]
    x, values = _old_inference(policy, old["critic"], points, 5, 4, torch.Generator().manual_seed(3))
    out = model.sample(points, 5, 4, score=True, generator=torch.Generator().manual_seed(3))
    assert torch.allclose(out["x"], x, atol=1e-5)
    assert torch.allclose(out["v_rot"], values[..., 0], atol=1e-5)
    assert torch.allclose(out["v_trans"], values[..., 1], atol=1e-5)
    if variant == "train_encoder":
        reference = old["reference"]
        assert torch.allclose(out["size"], reference["size"](reference["encoder"](points)), atol=1e-6)
        assert not torch.allclose(out["size"], policy["size"](policy["encoder"](points)), atol=1e-4)
    # the estimator ranks by those values
    from rfmpose.inference.loading import load_estimator

    est = load_estimator(str(path))
    assert est.stage == "ppo" and est.estimate_samples({"points": points})["R"].shape == (2, 3, 3)


@pytest.mark.parametrize("policy_ema", [False, True])
def test_an_old_layout_ppo_checkpoint_resumes_into_the_new_module(tmp_path, policy_ema):
    """Resuming (Lightning calls ``on_load_checkpoint``, then loads the state): the training
    weights are the policy ``net.*`` (not its average) and the critic, and the update count."""
    fm_hp = {**fakes.OLD_FM_HPARAMS, "encoder": TINY_ENCODER, "velocity": TINY_VELOCITY}
    path = tmp_path / "old_ppo.ckpt"
    old = fakes.old_ppo_checkpoint(path, fm_hp, policy_ema=policy_ema, critic_hidden_dim=16, critic_points=8,
                                   policy_ema_decay=0.5 if policy_ema else 0.0)
    spec = {key: fm_hp[key] for key in ("encoder", "pose", "velocity", "size_head")}
    module = PPOModule(spec, ppo={"critic_hidden_dim": 16, "critic_points": 8})
    ckpt = torch.load(path, weights_only=True)
    module.on_load_checkpoint(ckpt)
    module.load_state_dict(ckpt["state_dict"])
    for key, value in old["net"].state_dict().items():
        assert torch.equal(module.net.state_dict()[key], value), key
    for key, value in old["critic"].state_dict().items():
        assert torch.equal(module.net.critic.state_dict()[key], value), key
    assert int(module.updates) == 7
    with pytest.raises(UserError, match=r"ppo\.critic_points=8"):
        PPOModule(spec, ppo={"critic_hidden_dim": 16, "critic_points": 0}).on_load_checkpoint(
            torch.load(path, weights_only=True))


def test_an_old_layout_train_encoder_run_resumes_with_its_frozen_size_encoder(tmp_path):
    fm_hp = {**fakes.OLD_FM_HPARAMS, "encoder": TINY_ENCODER, "velocity": TINY_VELOCITY,
             "size_head": {"name": "mlp", "hidden_dim": 16}}
    path = tmp_path / "old_ppo.ckpt"
    old = fakes.old_ppo_checkpoint(path, fm_hp, critic_hidden_dim=16, critic_points=8, train_encoder=True)
    spec = {key: fm_hp[key] for key in ("encoder", "pose", "velocity", "size_head")}
    module = PPOModule(spec, ppo={"critic_hidden_dim": 16, "critic_points": 8, "train_encoder": True})
    ckpt = torch.load(path, weights_only=True)
    module.on_load_checkpoint(ckpt)
    module.load_state_dict(ckpt["state_dict"])
    for key, value in old["reference"]["encoder"].state_dict().items():
        assert torch.equal(module.net.size_encoder.state_dict()[key], value), key


@pytest.mark.parametrize("missing, message", [("critic_points", r"ppo\.critic_points=0"),
                                              ("actor_optimizer", r"ppo\.actor_optimizer=adam")])
def test_resuming_an_old_run_refuses_the_settings_it_was_not_trained_with(tmp_path, missing, message):
    fm_hp = {**fakes.OLD_FM_HPARAMS, "encoder": TINY_ENCODER, "velocity": TINY_VELOCITY}
    path = tmp_path / "old_ppo.ckpt"
    fakes.old_ppo_checkpoint(path, fm_hp, point_critic=missing != "critic_points", critic_hidden_dim=16,
                             critic_points=8)
    ckpt = torch.load(path, weights_only=True)
    ckpt["hyper_parameters"].pop(missing, None)
    spec = {key: fm_hp[key] for key in ("encoder", "pose", "velocity", "size_head")}
    module = PPOModule(spec, ppo={"critic_hidden_dim": 16, "critic_points": 64 if missing == "critic_points" else 8})
    with pytest.raises(UserError, match=message):
        module.on_load_checkpoint(ckpt)


def test_stage2_takes_the_cloud_filter_of_its_config_not_only_its_checkpoints():
    from rfmpose.api import DEFAULT_MODEL
    from rfmpose.cli import compose_config
    from rfmpose.training.ppo import PPOModule

    for name in ("none", "trim"):
        cfg = compose_config("fit", ["stage=ppo", f"init_from={DEFAULT_MODEL}", f"cloud_filter={name}"])
        assert PPOModule.from_config(cfg).net.spec["cloud_filter"]["name"] == name
