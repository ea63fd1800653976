"""The PPO stage: GAE, rewards, ratio = 1, the update's mechanics and value-guided inference."""

import math

import pytest
import torch

from rfmpose.categories import CATEGORIES
from rfmpose.geometry import rotations as rot
from rfmpose.training.fm import FlowMatchingModule
from rfmpose.training.ppo import (
    PPOModule,
    explained_variance,
    gae,
    gaussian_log_prob,
    group_advantages,
    step_rewards,
)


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


def _tiny_fm(tmp_path):
    fm = FlowMatchingModule(encoder={"name": "pointnet"}, repeats=2, ema_decay=0.9)
    with torch.no_grad():  # non-zero output heads, so the policy mean depends on x, t and the cloud
        for layer in fm.ema_net["velocity"].out:
            layer.weight.normal_(0.0, 0.05)
    path = tmp_path / "fm.ckpt"
    torch.save({"hyper_parameters": dict(fm.hparams), "state_dict": fm.state_dict(), "rfmpose": {"stage": "fm"}}, path)
    return fm, path


def _batch(categories, handle=None, n=64, seed=0):
    from rfmpose.testing.contracts import fake_object_batch

    b = fake_object_batch(len(categories), n, seed=seed)
    b["category"] = torch.tensor([CATEGORIES.index(c) for c in categories])
    if handle is not None:
        b["handle_visible"] = torch.tensor(handle)
    return b


def test_policy_and_reference_start_as_the_fm_ema_weights(tmp_path):
    fm, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), rollouts_per_object=2, rollout_steps=3)
    for a, b, c in zip(fm.ema_net.parameters(), ppo.net.parameters(), ppo.reference.parameters()):
        assert torch.equal(a, b) and torch.equal(a, c)
    assert ppo.ema_net is None


def test_foreign_checkpoint_is_refused(tmp_path):
    from rfmpose.errors import UserError

    path = tmp_path / "x.ckpt"
    torch.save({"rfmpose": {"stage": "ppo"}, "state_dict": {}, "hyper_parameters": {}}, path)
    with pytest.raises(UserError, match="expected a stage=fm checkpoint"):
        PPOModule.from_fm_checkpoint(str(path))


def test_rewards_use_the_symmetric_error_for_symmetric_objects(tmp_path):
    """A pose off only by a spin about y is perfect for a can and a hidden-handle mug, and
    wrong for a camera and a mug with a visible handle."""
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path))
    batch = _batch(["can", "mug", "camera", "mug"], handle=[True, False, True, True])
    spin = rot.rotation_about_y(torch.full((4,), 1.0))
    R_off = batch["R"] @ spin
    centroid = batch["points"].mean(1)
    x = ppo.pose.encode(R_off, batch["t"], centroid)[:, None]
    sym = ppo._symmetric_for(batch)
    rot_err, trans_err = ppo._errors(x, centroid, batch["R"], batch["t"], sym)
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
    before = [p.detach().clone() for p in ppo.net["velocity"].parameters()]
    warm = ppo.ppo_update(batch)
    assert warm["actor_active"] == 0.0 and "ratio_mean" not in warm
    assert all(torch.equal(a, b) for a, b in zip(before, ppo.net["velocity"].parameters()))
    stats = ppo.ppo_update(batch)
    assert stats["actor_active"] == 1.0
    for key in ("reward_rot", "reward_trans", "ratio_mean", "clip_frac", "approx_kl", "value_loss", "explained_var_rot"):
        assert key in stats
        assert math.isfinite(stats[key]) or key.startswith("explained")  # NaN for a constant target
    assert any(not torch.equal(a, b) for a, b in zip(before, ppo.net["velocity"].parameters()))
    # the frozen reference did not move
    ref = PPOModule.from_fm_checkpoint(str(path)).reference
    assert all(torch.equal(a, b) for a, b in zip(ref.parameters(), ppo.reference.parameters()))


def test_group_advantages_centre_each_group():
    returns = torch.tensor([[1.0, 3.0, 10.0, 10.0], [0.0, 4.0, 2.0, 8.0]])
    adv = group_advantages(returns, 2)
    assert torch.allclose(adv, torch.tensor([[-1.0, 1.0, 0.0, 0.0], [-2.0, 2.0, -3.0, 3.0]]))


def test_one_step_rollouts_share_their_group_path_up_to_the_one_noisy_step(tmp_path):
    _, path = _tiny_fm(tmp_path)
    k, g, h = 3, 2, 5
    ppo = PPOModule.from_fm_checkpoint(str(path), exploration="one_step", rollouts_per_object=k,
                                       groups_per_object=g, rollout_steps=h)
    batch = _batch(["camera", "laptop"])
    roll = ppo.rollout(batch, generator=torch.Generator().manual_seed(0))
    assert roll["x"].shape == (2, g * k, h, ppo.pose.dim) and roll["noisy_step"].shape == (2, g * k)
    cond = ppo.net["velocity"].condition(ppo.net["encoder"](batch["points"]))
    for i in range(2):
        for j in range(g):
            members = slice(j * k, (j + 1) * k)
            step = int(roll["noisy_step"][i, j * k])
            assert (roll["noisy_step"][i, members] == step).all()
            x = roll["x"][i, members]  # (K', H, D)
            # identical states up to and including the noisy step, different after it
            assert torch.equal(x[:, : step + 1], x[:1, : step + 1].expand(k, -1, -1))
            if step + 1 < h:
                assert not torch.allclose(x[0, step + 1], x[1, step + 1])
            # the action is the policy mean at every other step
            for s in range(h):
                mu = ppo.net["velocity"].velocity(x[:, s], s / h, cond[i : i + 1])
                noisy = not torch.allclose(roll["a"][i, members, s], mu, atol=1e-5)
                assert noisy == (s == step)


def test_one_step_update_trains_the_actor_on_the_noisy_steps(tmp_path):
    _, path = _tiny_fm(tmp_path)
    # the critic warm-up does not hold back one_step's actor: its advantages do not use the critic
    ppo = PPOModule.from_fm_checkpoint(str(path), exploration="one_step", rollouts_per_object=4,
                                       groups_per_object=2, rollout_steps=4, minibatch_size=8, ppo_epochs=2,
                                       critic_warmup_updates=5, target_kl=0.0, anchor_coef=1.0)
    seen = []
    original = ppo._actor_step

    def recording(opt, data, *args, **kwargs):
        seen.append(data)
        return original(opt, data, *args, **kwargs)

    ppo._actor_step = recording
    before = [p.detach().clone() for p in ppo.net["velocity"].parameters()]
    critic_before = [p.detach().clone() for p in ppo.critic.parameters()]
    stats = ppo.ppo_update(_batch(["camera", "laptop", "bowl"]))  # asserts ratio = 1 on the first minibatch
    assert stats["actor_active"] == 1.0 and abs(stats["ratio_mean"] - 1) < 0.5
    assert any(not torch.equal(a, b) for a, b in zip(before, ppo.net["velocity"].parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(critic_before, ppo.critic.parameters()))
    # the actor learned from the noisy steps only: one per trajectory, each action off the
    # (stage-1) policy mean at its state, with group-centred advantages
    data = seen[0]
    assert data["x"].shape[0] == 3 * 2 * 4
    with torch.no_grad():
        ref = ppo.reference
        mu = ref["velocity"].velocity(data["x"], data["t"], ref["velocity"].condition(ref["encoder"](_batch(["camera", "laptop", "bowl"])["points"]))[data["obj"]])
    assert ((data["a"] - mu).abs().amax(-1) > 1e-3).all()
    assert torch.allclose(data["mu_ref"], mu, atol=1e-5)  # the anchor's target at those states
    assert torch.allclose(data["adv_rot"].view(3, 2, 4).sum(-1), torch.zeros(3, 2), atol=1e-5)
    with pytest.raises(ValueError, match="rollouts_per_object >= 2"):
        PPOModule.from_fm_checkpoint(str(path), exploration="one_step", rollouts_per_object=1)
    with pytest.raises(ValueError, match="exploration must be one of"):
        PPOModule.from_fm_checkpoint(str(path), exploration="sometimes")


def _cfm_on(ppo, batch, seed=0):
    with torch.no_grad():
        torch.manual_seed(seed)
        x1 = ppo.encode_pose(batch["R"], batch["t"], batch["points"])
        return float(ppo._fm_loss(x1, ppo.net["velocity"].condition(ppo.net["encoder"](batch["points"]))))


@pytest.mark.parametrize("exploration", ["one_step", "every_step"])
def test_fm_coef_adds_the_flow_matching_loss_to_the_actor_steps(tmp_path, monkeypatch, exploration):
    """With every advantage 0 and no anchor, only ``fm_coef`` moves the policy, and it lowers
    the flow-matching loss of the update's objects; with ``fm_coef=0`` nothing moves."""
    import rfmpose.training.ppo as ppo_mod

    monkeypatch.setattr(ppo_mod, "group_advantages", lambda returns, group_size: returns * 0)
    gae = ppo_mod.gae
    monkeypatch.setattr(ppo_mod, "gae", lambda r, v, lam: (gae(r, v, lam)[0] * 0, gae(r, v, lam)[1]))
    _, path = _tiny_fm(tmp_path)
    batch = _batch(["camera", "laptop", "bowl", "mug"])
    settings = dict(exploration=exploration, rollouts_per_object=2, groups_per_object=1, rollout_steps=3,
                    minibatch_size=4, ppo_epochs=2, critic_warmup_updates=0, target_kl=0.0, anchor_coef=0.0,
                    actor_optimizer="adam", actor_lr=1e-3, sigma=1.0)
    still = PPOModule.from_fm_checkpoint(str(path), **settings)
    before = [p.detach().clone() for p in still.net["velocity"].parameters()]
    stats = still.ppo_update(batch)
    assert "fm_loss" not in stats
    assert all(torch.equal(a, b) for a, b in zip(before, still.net["velocity"].parameters()))

    ppo = PPOModule.from_fm_checkpoint(str(path), **settings, fm_coef=1.0)
    start = _cfm_on(ppo, batch)
    for _ in range(5):
        stats = ppo.ppo_update(batch)
    assert math.isfinite(stats["fm_loss"])
    assert _cfm_on(ppo, batch) < 0.97 * start
    with pytest.raises(ValueError, match="fm_coef must be >= 0"):
        PPOModule.from_fm_checkpoint(str(path), fm_coef=-1.0)


def test_policy_ema_is_what_inference_runs_and_survives_a_checkpoint(tmp_path):
    import lightning

    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), policy_ema_decay=0.75, rollouts_per_object=2, groups_per_object=1,
                                       rollout_steps=3, minibatch_size=4, target_kl=0.0, actor_lr=1e-3, sigma=1.0)
    start = [p.detach().clone() for p in ppo.net.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(start, ppo.policy_ema.parameters()))
    batch = _batch(["camera", "laptop", "mug"])
    ppo.ppo_update(batch)
    # one update: the average moved a quarter of the way from the start to the policy
    for s0, e, c in zip(start, ppo.policy_ema.parameters(), ppo.net.parameters()):
        assert torch.allclose(e, 0.75 * s0 + 0.25 * c, atol=1e-6)
    assert any(not torch.equal(e, c) for e, c in zip(ppo.policy_ema.parameters(), ppo.net.parameters()))

    def sampled(module):
        return module.sample_with_values(batch["points"], 4, 3, generator=torch.Generator().manual_seed(3))["x"]

    plain = PPOModule.from_fm_checkpoint(str(path))  # no average: inference runs its policy
    plain.net.load_state_dict(ppo.policy_ema.state_dict())
    plain.critic.load_state_dict(ppo.critic.state_dict())
    assert torch.allclose(sampled(ppo), sampled(plain), atol=1e-6)
    assert not torch.allclose(sampled(ppo), sampled(PPOModule.from_fm_checkpoint(str(path))), atol=1e-6)

    # the rollouts stay on-policy: their mean actions are the policy's, not the average's
    roll = ppo.rollout(batch, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        x0, feature = roll["x"][:, :, 0], ppo.net["encoder"](batch["points"])
        mu = ppo.net["velocity"].velocity(x0, 0.0, ppo.net["velocity"].condition(feature))
    off_mean = (roll["noisy_step"] == 0)[..., None]
    assert torch.allclose(torch.where(off_mean, mu, roll["a"][:, :, 0]), mu, atol=1e-5)

    ckpt = tmp_path / "ppo.ckpt"
    torch.save({"hyper_parameters": dict(ppo.hparams), "state_dict": ppo.state_dict(), "rfmpose": {"stage": "ppo"},
                "pytorch-lightning_version": lightning.__version__}, ckpt)
    loaded = PPOModule.load_from_checkpoint(str(ckpt), weights_only=False)
    assert torch.allclose(sampled(loaded), sampled(ppo), atol=1e-6)
    with pytest.raises(ValueError, match="policy_ema_decay must be in"):
        PPOModule.from_fm_checkpoint(str(path), policy_ema_decay=1.0)


def test_sgd_actor_takes_plain_gradient_steps(tmp_path):
    _, path = _tiny_fm(tmp_path)
    settings = dict(rollouts_per_object=2, groups_per_object=2, rollout_steps=3, ppo_epochs=1, minibatch_size=0,
                    target_kl=0.0, anchor_coef=0.0, actor_clip_grad_norm=0.0, sigma=1.0)
    ppo = PPOModule.from_fm_checkpoint(str(path), actor_optimizer="sgd", actor_lr=0.5, **settings)
    actor_opt, critic_opt = ppo.configure_optimizers()
    assert type(actor_opt) is torch.optim.SGD and type(critic_opt) is torch.optim.Adam
    grads = []
    original = ppo._clip

    def record(optimizer, max_norm):  # the actor's gradient, as its one step will use it
        if optimizer is ppo._optimizers()[0]:
            grads.append([p.grad.detach().clone() for p in ppo.net["velocity"].parameters()])
        return original(optimizer, max_norm)

    ppo._clip = record
    before = [p.detach().clone() for p in ppo.net["velocity"].parameters()]
    ppo.ppo_update(_batch(["camera", "laptop", "mug"]))
    assert len(grads) == 1  # minibatch_size=0: every transition in one minibatch; one epoch: one step
    for b, g, p in zip(before, grads[0], ppo.net["velocity"].parameters()):
        assert torch.allclose(p, b - 0.5 * g, atol=1e-6)
    with pytest.raises(ValueError, match="actor_optimizer must be one of"):
        PPOModule.from_fm_checkpoint(str(path), actor_optimizer="lbfgs")
    with pytest.raises(ValueError, match="minibatch_size must be >= 0"):
        PPOModule.from_fm_checkpoint(str(path), minibatch_size=-1)


def test_resuming_with_the_other_optimizer_is_a_clear_error(tmp_path):
    from rfmpose.errors import UserError

    _, path = _tiny_fm(tmp_path)
    adam_run = PPOModule.from_fm_checkpoint(str(path), actor_optimizer="adam")
    ckpt = {"hyper_parameters": dict(adam_run.hparams), "state_dict": adam_run.state_dict()}
    resumed = PPOModule.from_fm_checkpoint(str(path))  # today's defaults: sgd
    resumed._trainer = object()  # as during `stage.resume`: the optimisers exist already
    with pytest.raises(UserError, match="ppo.actor_optimizer=adam"):
        resumed.on_load_checkpoint(ckpt)
    resumed._trainer = None  # loading for inference takes the checkpoint's setting
    resumed.on_load_checkpoint(ckpt)
    assert resumed.hparams.actor_optimizer == "adam"


def test_aggregate_rewards_score_each_trajectory_averaged_with_the_other_groups(tmp_path):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), actor_return="aggregate", rollouts_per_object=2, groups_per_object=3)
    batch = _batch(["camera", "can"])
    sym = ppo._symmetric_for(batch)
    centroid = batch["points"].mean(1)
    g = torch.Generator().manual_seed(0)
    R = rot.rot6d_to_matrix(torch.randn(2, 6, 6, generator=g))
    t = batch["t"][:, None] + 0.02 * torch.randn(2, 6, 3, generator=g)
    x = ppo.pose.encode(R, t, centroid[:, None])
    r_rot, r_trans = ppo._aggregate_rewards(x, centroid, batch, sym, groups=3)
    R, t = ppo.pose.decode(x, centroid[:, None])
    for o in range(2):
        for i in range(6):
            others = [j for j in range(3) if j != i // 2]
            mats = [R[o, 2 * j : 2 * j + 2].mean(0) for j in others] + [R[o, i]]
            trans = [t[o, 2 * j : 2 * j + 2].mean(0) for j in others] + [t[o, i]]
            mean_R = rot.project_to_so3(torch.stack(mats).mean(0))
            e_rot = torch.rad2deg(rot.rotation_error(mean_R, batch["R"][o], bool(sym[o])))
            e_trans = (torch.stack(trans).mean(0) - batch["t"][o]).norm() * 100
            want_rot, want_trans = step_rewards(e_rot, e_trans, 5.0, 2.0, 1.0)
            assert r_rot[o, i] == pytest.approx(float(want_rot), abs=1e-5)
            assert r_trans[o, i] == pytest.approx(float(want_trans), abs=1e-5)
    # every candidate at the truth: the best reward for all
    x_true = ppo.pose.encode(batch["R"][:, None].expand(2, 6, 3, 3), batch["t"][:, None].expand(2, 6, 3), centroid[:, None])
    best = ppo._aggregate_rewards(x_true, centroid, batch, sym, groups=3)
    # (float32 arccos near 1 resolves the can's axis angle to ~0.03°)
    assert torch.allclose(best[0], torch.full((2, 6), 2.0), atol=1e-2) and torch.allclose(best[1], torch.full((2, 6), 2.0), atol=1e-4)
    # and an update uses them: the actor's advantages are their group-centred values
    import rfmpose.training.ppo as ppo_mod

    rolls, seen = [], []
    rollout = ppo.rollout
    ppo.rollout = lambda b, generator=None: rolls.append(rollout(b, generator)) or rolls[-1]
    original = ppo_mod.group_advantages
    ppo_mod.group_advantages = lambda returns, group_size: seen.append(returns) or original(returns, group_size)
    try:
        ppo.ppo_update(batch)
    finally:
        ppo_mod.group_advantages = original
    assert torch.equal(seen[0], rolls[0]["agg_r_rot"]) and torch.equal(seen[1], rolls[0]["agg_r_trans"])
    with pytest.raises(ValueError, match="actor_return=aggregate needs exploration=one_step"):
        PPOModule.from_fm_checkpoint(str(path), actor_return="aggregate", exploration="every_step")


def test_checkpoints_from_before_one_step_exploration_load_as_every_step(tmp_path):
    import lightning

    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), exploration="every_step", rollouts_per_object=2)
    hp = {k: v for k, v in dict(ppo.hparams).items() if k not in ("exploration", "groups_per_object", "actor_optimizer")}
    old = tmp_path / "old_ppo.ckpt"
    torch.save({"hyper_parameters": hp, "state_dict": ppo.state_dict(), "rfmpose": {"stage": "ppo"},
                "pytorch-lightning_version": lightning.__version__}, old)
    loaded = PPOModule.load_from_checkpoint(str(old), weights_only=False)
    assert (loaded.hparams.exploration, loaded.hparams.actor_optimizer) == ("every_step", "adam")


@pytest.mark.parametrize("exploration", ["one_step", "every_step"])
def test_ratio_assertion_catches_a_mismatched_recomputation(tmp_path, monkeypatch, exploration):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), exploration=exploration, rollouts_per_object=2, rollout_steps=3,
                                       critic_warmup_updates=0)
    original = ppo.rollout

    def shifted(batch, generator=None):
        out = original(batch, generator)
        out["logp"] = out["logp"] - 0.1  # as if the rollout had used other inputs
        return out

    monkeypatch.setattr(ppo, "rollout", shifted)
    with pytest.raises(AssertionError, match="ratio on the first minibatch is not 1"):
        ppo.ppo_update(_batch(["camera", "laptop"]))


@pytest.mark.parametrize("exploration", ["one_step", "every_step"])
def test_exploding_ratio_stops_with_a_clear_message(tmp_path, monkeypatch, exploration):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), exploration=exploration, rollouts_per_object=2, rollout_steps=3, critic_warmup_updates=0,
                                       minibatch_size=2, max_ratio=1.5, ppo_epochs=3, target_kl=0.0,
                                       actor_lr=10.0, actor_clip_grad_norm=0.0)
    with pytest.raises(FloatingPointError, match="ratio exploded|not finite"):
        ppo.ppo_update(_batch(["camera", "laptop"]))


def test_value_guided_estimate_and_candidates(tmp_path):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path))
    batch = _batch(["camera", "bowl", "mug"])
    out = ppo.estimate(batch, num_candidates=6, steps=3, return_candidates=True)
    assert out["R"].shape == (3, 3, 3) and out["t"].shape == (3, 3)
    assert out["candidates_v_rot"].shape == (3, 6) and out["candidates_R"].shape == (3, 6, 3, 3)
    for ranker in ("value", "none", "random", "oracle", "auto"):
        o = ppo.estimate(batch, num_candidates=6, steps=3, ranker=ranker)
        assert torch.allclose(torch.linalg.det(o["R"]), torch.ones(3), atol=1e-4)


def test_policy_mean_is_deterministic_given_the_noise(tmp_path):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path))
    batch = _batch(["camera", "laptop"])
    a = ppo.estimate(batch, 4, 3, generator=torch.Generator().manual_seed(1))
    b = ppo.estimate(batch, 4, 3, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a["R"], b["R"]) and torch.equal(a["t"], b["t"])


def _fast_cfg(tmp_path, name, *overrides):
    from omegaconf import OmegaConf

    from rfmpose.cli import compose_config

    cfg = compose_config("fit", ["debug=fast", "sampling.num_candidates=3", "sampling.steps=2",
                                 "encoder.widths=[16,32]", *overrides])
    cfg.data = OmegaConf.create({"name": "fake", "num_points": 64, "batch_size": 4, "train_size": 16, "val_size": 8})
    cfg.run_dir = str(tmp_path / name)
    return cfg


def test_fit_stage_ppo_debug_fast_from_an_fm_checkpoint(tmp_path, capsys):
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
    assert ckpt["rfmpose"]["stage"] == "ppo"
    assert any(k.startswith("critic.") for k in ckpt["state_dict"])
    assert any(k.startswith("net.velocity.") for k in ckpt["state_dict"])
    # loads without Hydra or the FM file, and ranks by value by default
    loaded = PPOModule.load_from_checkpoint(str(last), map_location="cpu")
    assert loaded.hparams.rollouts_per_object == 2
    est = load_estimator(str(last), cfg=cfg)
    from rfmpose.testing.contracts import fake_object_batch

    res = est.estimate(fake_object_batch(2, 64))
    assert res["R"].shape == (2, 3, 3)
    csv = (tmp_path / "ppo" / "csv" / "metrics.csv").read_text()
    for key in ("train/reward_rot", "train/reward_trans", "train/value_loss", "train/explained_var_rot"):
        assert key in csv
    # what tools/plot_ppo_curves.py plots: rewards and validation against PPO updates
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "plot_ppo_curves", Path(__file__).resolve().parents[2] / "tools" / "plot_ppo_curves.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    curves = tool.read_curves(tmp_path / "ppo")
    assert curves["train/reward_rot"][0][-1] == float(loaded.updates)
    assert curves["val/5deg2cm"][0] == [float(loaded.updates)]


def test_fit_stage_ppo_needs_init_from(tmp_path):
    from rfmpose.errors import UserError
    from rfmpose.tasks import fit

    with pytest.raises(UserError, match="init_from"):
        fit.run(_fast_cfg(tmp_path, "ppo", "stage=ppo"))


def test_untrained_policy_samples_exactly_what_the_flow_samples(tmp_path):
    """Before any update the policy mean is the stage-1 sampler: same candidates, same pose."""
    fm, path = _tiny_fm(tmp_path)
    with torch.no_grad():
        for p in fm.ema_net.parameters():  # non-zero heads, so the flow actually moves
            p.add_(0.05 * torch.randn_like(p))
    torch.save({"hyper_parameters": dict(fm.hparams), "state_dict": fm.state_dict(), "rfmpose": {"stage": "fm"}}, path)
    ppo = PPOModule.from_fm_checkpoint(str(path))
    batch = _batch(["camera", "laptop", "mug"])
    a = fm.estimate(batch, 5, 4, ranker="none", aggregator="markley", generator=torch.Generator().manual_seed(3))
    b = ppo.estimate(batch, 5, 4, ranker="none", aggregator="markley", generator=torch.Generator().manual_seed(3))
    assert torch.allclose(a["R"], b["R"], atol=1e-5) and torch.allclose(a["t"], b["t"], atol=1e-6)


def test_oracle_ranker_is_refused_outside_evaluation():
    with pytest.raises(ValueError, match="ground truth"):
        FlowMatchingModule(encoder={"name": "pointnet"}, ranker="oracle")


def test_gradient_transfer_tool_moves_along_each_direction(tmp_path, tiny_world, capsys):
    """tools/gradient_transfer.py on the tiny world: every direction is scored, a step along
    the PPO gradient changes the held-out score, a random one (spread over every weight) does
    not measurably, and too few objects is a one-line error."""
    import importlib.util
    import json
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "gradient_transfer", Path(__file__).resolve().parents[2] / "tools" / "gradient_transfer.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    _, path = _tiny_fm(tmp_path)
    out = tmp_path / "transfer.json"
    assert tool.main(["--fm", str(path), "--root", str(tiny_world), "--sizes", "4", "8", "--held-out", "8",
                      "--batch", "4", "--steps", "0.5", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["gradient_norms"]) == {"ppo_4", "ppo_8", "fm_8", "random"}
    assert all(v > 0 for v in res["gradient_norms"].values())
    base = res["base"]["held_out"]
    assert res["moves"]["ppo_8@0.5"]["held_out"][0] != base[0]
    assert res["moves"]["random@0.5"]["held_out"][0] == pytest.approx(base[0], abs=2e-3)
    with pytest.raises(SystemExit):
        tool.main(["--fm", str(path), "--root", str(tiny_world), "--sizes", "4000", "--held-out", "8", "--batch", "4"])
    assert "fewer training or test objects" in capsys.readouterr().err


def test_critic_reads_the_cloud_in_each_states_frame(tmp_path, monkeypatch):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), critic_points=8)
    batch = _batch(["camera", "mug"], n=40)
    points = batch["points"]
    picked = ppo.critic.select_points(points)
    # an even, deterministic stride through the cloud
    assert picked.shape == (2, 8, 3) and torch.equal(picked, points[:, ::5])
    seen = {}
    original = ppo.critic.forward

    def forward(x, t, cond, local_points=None):
        seen["local"] = local_points
        return original(x, t, cond, local_points)

    monkeypatch.setattr(ppo.critic, "forward", forward)
    centroid = points.mean(1)
    x = ppo.pose.encode(batch["R"], batch["t"], centroid)[:, None].repeat(1, 3, 1)  # 3 candidates at the truth
    ctx = ppo.critic_context(ppo.net["encoder"](points), points)
    values = ppo.critic_values(x, 0.5, ctx)
    assert values.shape == (2, 3, 2)
    scale = (points - centroid[:, None]).norm(dim=-1).mean(1)
    expected = torch.einsum("bji,bnj->bni", batch["R"], picked - batch["t"][:, None]) / scale[:, None, None]
    assert torch.allclose(seen["local"], expected.repeat_interleave(3, 0), atol=1e-5)
    # the flat form, with object indices, gives the same values
    flat = ppo.critic_values(x.reshape(6, -1), torch.full((6,), 0.5), ctx, obj=torch.arange(2).repeat_interleave(3))
    assert torch.allclose(flat.view(2, 3, 2), values, atol=1e-6)
    # the same states and global feature with another cloud: only the points branch can see it
    turned = dict(ctx, points=torch.einsum("ij,bnj->bni", rot.rotation_about_y(torch.tensor(1.0)), picked - centroid[:, None])
                  + centroid[:, None])
    assert not torch.allclose(ppo.critic_values(x, 0.5, turned), values)
    with pytest.raises(ValueError, match="need obj"):
        ppo.critic_values(x.reshape(6, -1), 0.5, ctx)
    with pytest.raises(ValueError, match="critic_points must be >= 0"):
        PPOModule.from_fm_checkpoint(str(path), critic_points=-1)


def test_critic_learns_the_ranked_states_in_its_own_passes(tmp_path, monkeypatch):
    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), rollouts_per_object=2, groups_per_object=2, rollout_steps=3,
                                       critic_points=4, critic_epochs=3, critic_minibatch_size=3, target_kl=0.0)
    assert not ppo.critic_learns_every_state  # auto with one_step: s_{H-1} only
    batch = _batch(["camera", "laptop", "bowl", "mug"])
    roll = ppo.rollout(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isnan(roll["v_rot"][..., :2]).all() and torch.isfinite(roll["v_rot"][..., 2]).all()
    steps = []
    original = ppo._critic_step

    def counted(opt, data, idx, feature, points, log):
        steps.append((len(idx), set(data["t"][idx].tolist())))
        return original(opt, data, idx, feature, points, log)

    monkeypatch.setattr(ppo, "_critic_step", counted)
    before = [p.detach().clone() for p in ppo.critic.parameters()]
    stats = ppo.ppo_update(batch)
    # 4 objects x 4 trajectories = 16 last states; minibatches of 3: 6 steps a pass, 3 passes
    assert [n for n, _ in steps] == [3, 3, 3, 3, 3, 1] * 3
    assert all(t == pytest.approx(2 / 3) for _, ts in steps for t in ts)
    assert all(not torch.equal(a, b) for a, b in zip(before, ppo.critic.parameters()))
    assert math.isfinite(stats["value_loss"]) and math.isfinite(stats["explained_var_rot"])
    # the paper's form: every state, one critic step next to each actor step
    paper = PPOModule.from_fm_checkpoint(str(path), exploration="every_step", rollouts_per_object=2, rollout_steps=3,
                                         critic_points=0, critic_epochs=0)
    assert paper.critic_learns_every_state
    assert torch.isfinite(paper.rollout(batch)["v_rot"]).all()
    # one_step with every state, and the paper's step count: one critic step per actor step
    every = PPOModule.from_fm_checkpoint(str(path), rollouts_per_object=2, groups_per_object=2, rollout_steps=3,
                                         critic_points=4, critic_states="all", critic_epochs=0, target_kl=0.0)
    assert every.critic_learns_every_state and torch.isfinite(every.rollout(batch)["v_rot"]).all()
    steps.clear()
    monkeypatch.setattr(every, "_critic_step", lambda opt, data, idx, feature, points, log: steps.append(len(idx)))
    every.ppo_update(batch)
    assert steps == [4 * 4 * 3]  # all 48 states in the one step the actor takes (minibatch_size=0)
    with pytest.raises(ValueError, match="critic_states=last needs exploration=one_step"):
        PPOModule.from_fm_checkpoint(str(path), exploration="every_step", critic_states="last")
    with pytest.raises(ValueError, match="critic_states must be one of"):
        PPOModule.from_fm_checkpoint(str(path), critic_states="first")


def test_checkpoints_from_before_the_point_critic_load_with_the_papers_critic(tmp_path):
    import lightning

    from rfmpose.errors import UserError

    _, path = _tiny_fm(tmp_path)
    ppo = PPOModule.from_fm_checkpoint(str(path), critic_points=0)
    hp = {k: v for k, v in dict(ppo.hparams).items()
          if k not in ("critic_points", "critic_states", "critic_epochs", "critic_minibatch_size")}
    old = tmp_path / "old_ppo.ckpt"
    ckpt = {"hyper_parameters": hp, "state_dict": ppo.state_dict(), "rfmpose": {"stage": "ppo"},
            "pytorch-lightning_version": lightning.__version__}
    torch.save(ckpt, old)
    loaded = PPOModule.load_from_checkpoint(str(old), weights_only=False)
    assert loaded.critic.num_points == 0 and loaded.hparams.critic_points == 0
    batch = _batch(["camera", "mug"])
    assert torch.equal(loaded.estimate(batch, 4, 3, generator=torch.Generator().manual_seed(0))["R"],
                       ppo.estimate(batch, 4, 3, generator=torch.Generator().manual_seed(0))["R"])
    resumed = PPOModule.from_fm_checkpoint(str(path))  # today's defaults: a point critic
    resumed._trainer = object()  # as during `stage.resume`
    with pytest.raises(UserError, match="ppo.critic_points=0"):
        resumed.on_load_checkpoint(ckpt)
