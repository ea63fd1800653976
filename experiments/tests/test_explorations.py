"""``one_step_aggregate``: its advantages, by hand and against a recomputation, and its place
in the registry and in a PPO update."""

from __future__ import annotations

import math

import pytest
import torch

from rfmpose.categories import CATEGORIES
from rfmpose.training.settings import PPOSettings


def _batch(b=2, n=48, seed=0):
    from rfmpose.testing.contracts import fake_object_batch

    batch = fake_object_batch(b, n, seed=seed)
    batch["category"] = torch.tensor([CATEGORIES.index(c) for c in ("laptop", "camera", "mug", "bowl")[:b]])
    return batch


def _rz(deg):
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


class _IdentityPose:
    """A parameterisation whose pose vector is the rotation matrix and the translation."""

    def decode(self, x, centroid):
        return x[..., :9].reshape(*x.shape[:-1], 3, 3), x[..., 9:] + centroid


def test_aggregate_rewards_match_a_hand_computation():
    """Two groups of two trajectories, one laptop at the identity: only trajectory (0, 0) is
    rotated, by 60° about z. Its estimate is the chordal mean of Rz(60°) and group 1's mean (I):
    Rz(30°). Trajectory (0, 1): mean(I, I) = I. Group 1's: the projection of (I + Rz(60°))/2·½ +
    I·½, a rotation about z by atan2(sin 60°, cos 60° + 3)."""
    from rfmpose_experiments.explorations import aggregate_rewards

    eye, r60 = torch.eye(3), _rz(60.0)
    R = torch.stack([r60, eye, eye, eye])[None]  # (1, 4, 3, 3)
    t = torch.tensor([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])[None]
    x = torch.cat([R.reshape(1, 4, 9), t], -1)
    batch = {"points": torch.zeros(1, 8, 3), "R": eye[None], "t": torch.zeros(1, 3),
             "category": torch.tensor([CATEGORIES.index("laptop")])}
    s = PPOSettings(tau_rot_deg=5.0, tau_trans_cm=2.0, reward_bonus=1.0)
    r_rot, r_trans = aggregate_rewards(_IdentityPose(), x, batch, groups=2, settings=s)
    phi = math.degrees(math.atan2(math.sin(math.radians(60)), math.cos(math.radians(60)) + 3))
    rot_err = torch.tensor([30.0, 0.0, phi, phi])
    # translations (own + the other group's mean) / 2: group 0's are 0 and 2 cm, group 1's 0
    # (group 0's mean: 1 cm), so (0 + 0)/2, (2 + 0)/2 and (0 + 1)/2 twice
    trans_err = torch.tensor([0.0, 1.0, 0.5, 0.5])
    expected_rot = torch.exp(-rot_err / 5.0) + (rot_err < 5.0).float()
    expected_trans = torch.exp(-trans_err / 2.0) + (trans_err < 2.0).float()
    assert torch.allclose(r_rot[0], expected_rot, atol=1e-4)
    assert torch.allclose(r_trans[0], expected_trans, atol=1e-4)


def test_rollout_advantages_sum_to_zero_per_group_and_match_a_recomputation(tiny_fm):
    """The rollout's actor advantages are ½(Â_rot + Â_trans) of the aggregate rewards of the
    final poses, minus the group's mean; its draws and critic part are ``one_step``'s."""
    from rfmpose import registry
    from rfmpose.training.ppo.exploration import OneStepExploration, simulate
    from rfmpose.training.ppo.module import PPOModule
    from rfmpose_experiments.explorations import OneStepAggregateExploration, aggregate_rewards

    settings = dict(rollout_steps=4, rollouts_per_object=3, groups_per_object=2, critic_points=8, critic_hidden_dim=16)
    module = PPOModule.from_fm_checkpoint(str(tiny_fm), exploration="one_step_aggregate", **settings)
    assert isinstance(module.exploration, OneStepAggregateExploration)
    assert isinstance(registry.build("exploration", "one_step_aggregate"), OneStepExploration)
    net, s, batch = module.net, module.settings, _batch()
    roll = module.exploration.rollout(net, batch, s, generator=torch.Generator().manual_seed(3))
    b, groups, group, h = 2, 2, 3, 4
    adv = roll.actor["adv"].view(b, groups, group)
    assert torch.allclose(adv.sum(-1), torch.zeros(b, groups), atol=1e-5)
    assert adv.abs().sum() > 0

    # the same draws as the strategy, then the aggregate from the simulated final poses
    g = torch.Generator().manual_seed(3)
    x = torch.randn(b, groups, net.pose.dim, generator=g).repeat_interleave(group, 1)
    noisy = torch.randint(0, h, (b, groups), generator=g).repeat_interleave(group, 1)
    sim = simulate(net, batch, x, s, noisy_step=noisy, generator=g)
    final = sim["x"][:, :, -1] + sim["a"][:, :, -1] / h
    r_rot, r_trans = aggregate_rewards(net.pose, final, batch, groups, s)
    expected = 0.5 * ((r_rot - r_rot.view(b, groups, group).mean(-1).repeat_interleave(group, 1))
                      + (r_trans - r_trans.view(b, groups, group).mean(-1).repeat_interleave(group, 1)))
    assert torch.allclose(roll.actor["adv"], expected.reshape(-1), atol=1e-5)
    # the last state's pose is the rollout's final pose: its reward is the simulation's last one
    own_rot, _ = step_rewards_of(net, final, batch, s)
    assert torch.allclose(own_rot, sim["r_rot"][..., -1], atol=1e-5)

    base = OneStepExploration().rollout(net, batch, s, generator=torch.Generator().manual_seed(3))
    for key in ("x", "t", "a", "logp", "obj"):
        assert torch.allclose(roll.actor[key].float(), base.actor[key].float())
    for key in ("x", "target"):
        assert torch.allclose(roll.critic[key], base.critic[key])
    assert not torch.allclose(roll.actor["adv"], base.actor["adv"])


def step_rewards_of(net, x, batch, s):
    from rfmpose.training.ppo.objectives import vector_pose_errors, step_rewards, symmetric_for

    e_rot, e_trans = vector_pose_errors(net.pose, x, batch["points"].mean(1), batch["R"], batch["t"], symmetric_for(batch))
    return step_rewards(e_rot, e_trans, s.tau_rot_deg, s.tau_trans_cm, s.reward_bonus)


def test_one_step_aggregate_in_a_ppo_update(tiny_fm):
    from rfmpose.training.ppo.module import PPOModule

    module = PPOModule.from_fm_checkpoint(str(tiny_fm), exploration="one_step_aggregate", rollout_steps=3,
                                          rollouts_per_object=2, groups_per_object=2, critic_points=8,
                                          critic_hidden_dim=16, critic_epochs=1)
    before = [p.detach().clone() for p in module.net.velocity.parameters()]
    stats = module.ppo_update(_batch())
    assert stats["actor_active"] == 1.0 and stats["ratio_mean"] == pytest.approx(1.0, abs=1e-3)
    assert 0.0 <= stats["aggregate_reward_rot"] <= 2.0
    assert any(not torch.equal(p, q) for p, q in zip(before, module.net.velocity.parameters()))


def test_one_step_aggregate_needs_a_group_baseline(tiny_fm):
    from rfmpose.training.ppo.module import PPOModule

    with pytest.raises(ValueError, match="one_step_aggregate needs ppo.rollouts_per_object >= 2"):
        PPOModule.from_fm_checkpoint(str(tiny_fm), exploration="one_step_aggregate", rollout_steps=2,
                                     rollouts_per_object=1, critic_points=8, critic_hidden_dim=16)


def test_exploration_contract(rfmpose_contract):
    """rfmpose's contract check of the exploration kind, where it has one."""
    from rfmpose.testing.contracts import CHECKS

    if "exploration" not in CHECKS:
        pytest.skip("rfmpose.testing.contracts has no check of the exploration kind")
    rfmpose_contract("exploration", "one_step_aggregate")
