"""``one_step_aggregate``: one-step exploration whose actor is scored by the averaged estimate.

The port of the retired ``ppo.actor_return=aggregate`` (rfmpose 0.1.0 before the model/recipe split, ``rfmpose/training/ppo.py``:
``_aggregate_rewards`` and ``one_step_actor_set``). ``experiments/findings/ppo.md`` (points 7
and 8) measured it with ``experiments/probes/ppo_probe.py``: at 4 groups per object its signal
was too weak (5°2cm of the mean 52.4 and 50.3 after 10 and 20 updates, against 53.0 and 52.6
for ``one_step``), so it left the product config.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from rfmpose.geometry import rotations as rot
from rfmpose.training.ppo.exploration import OneStepExploration
from rfmpose.training.ppo.objectives import group_advantages, step_rewards, symmetric_for


def aggregate_rewards(pose: Any, x: Tensor, batch: Mapping[str, Any], groups: int,
                      settings: Any) -> tuple[Tensor, Tensor]:
    """Rewards ``(B, G·K')`` of each trajectory's final pose averaged with the other groups'.

    A group's stand-in candidate is the mean of its ``K'`` final rotation matrices (and
    translations); trajectory ``i`` of group ``g`` is scored by the projected mean of its own
    rotation and the other ``G − 1`` groups' mean rotations (translations likewise): the
    estimate that ``aggregator=mean`` would output from ``G`` candidates with ``i`` as group
    ``g``'s.

    Args:
        pose: The pose parameterisation (``model.pose``).
        x: Final pose vectors ``(B, G·K', D)``, groups of ``K'`` adjacent trajectories.
        batch: The objects (``points``, ``R``, ``t``, ``category``).
        groups: G.
        settings: PPO settings (the reward's τ and b).
    """
    b, n = x.shape[:2]
    k = n // groups
    R, t = pose.decode(x, batch["points"].mean(1)[:, None])
    group_R, group_t = R.view(b, groups, k, 3, 3).mean(2), t.view(b, groups, k, 3).mean(2)
    others_R = (group_R.sum(1, keepdim=True) - group_R).repeat_interleave(k, dim=1)
    others_t = (group_t.sum(1, keepdim=True) - group_t).repeat_interleave(k, dim=1)
    mean_R, mean_t = rot.project_to_so3((others_R + R) / groups), (others_t + t) / groups
    symmetric = symmetric_for(batch)[:, None].expand(-1, n)
    rot_err = torch.rad2deg(rot.rotation_error(mean_R, batch["R"][:, None].expand(-1, n, 3, 3), symmetric))
    trans_err = (mean_t - batch["t"][:, None]).norm(dim=-1) * 100.0
    return step_rewards(rot_err, trans_err, settings.tau_rot_deg, settings.tau_trans_cm, settings.reward_bonus)


class OneStepAggregateExploration(OneStepExploration):
    """``one_step`` rollouts; each trajectory's advantage is the reward of the chordal mean of
    its final pose with the other groups' mean final poses, minus its group's mean.

    So the actor learns how its candidate moves the averaged estimate that inference outputs,
    rather than the candidate alone. The draws, the actor's transitions (the noisy step) and the
    critic's states and targets are ``one_step``'s, so with the same generator both strategies
    roll out the same trajectories.
    """

    name = "one_step_aggregate"

    def advantages(self, model, batch, sim, noisy, settings):
        """The reward of each trajectory's final pose averaged with the other groups', minus its
        group's mean; the mean aggregate rewards for the logs."""
        h, group = int(settings.rollout_steps), int(settings.rollouts_per_object)
        final = sim["x"][:, :, -1] + sim["a"][:, :, -1] / h
        r_rot, r_trans = aggregate_rewards(model.pose, final, batch, int(settings.groups_per_object), settings)
        adv = 0.5 * (group_advantages(r_rot, group) + group_advantages(r_trans, group))
        return adv, {"aggregate_reward_rot": float(r_rot.mean()), "aggregate_reward_trans": float(r_trans.mean())}
