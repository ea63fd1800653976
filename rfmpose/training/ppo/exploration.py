"""Exploration strategies of stage 2 (registry kind ``exploration``): how the policy's rollouts
are drawn and what each learner trains on.

Flow sampling is an MDP: the state is ``s_h = (O, x_h, t_h)``, the action ``a_h ~ N(μ_h, σ² I)``
with ``μ_h = πθ(s_h)`` (the velocity field) and the transition ``x_{h+1} = x_h + a_h / H``. Every
step is rewarded, for rotation and translation separately, by how close its end-point estimate
``x̂ = x_{h+1} + (1 − t_{h+1}) a_h`` is to the ground truth (:func:`simulate`).

A strategy turns a batch of objects into a :class:`Rollout`: the actor's transitions with their
advantages, and the critic's states with their targets. Interface::

    rollout = strategy.rollout(model, batch, settings, generator=None)

``advantages_read_critic`` says whether the advantages come from the critic (then the recipe
lets the critic warm up first); ``check(settings)`` refuses settings the strategy cannot use. A plugin registers its own strategy under an entry point of the
group ``rfmpose.explorations``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from rfmpose.registry import register
from rfmpose.training.ppo.objectives import action_sigma, gae, gaussian_log_prob, group_advantages, vector_pose_errors, step_rewards, symmetric_for


@dataclass
class Rollout:
    """What one PPO update learns from.

    Attributes:
        actor: The actor's transitions: ``obj (M,)`` (object index), ``x (M, D)``, ``t (M,)``,
            ``a (M, D)``, ``logp (M,)`` (the action's log-probability when drawn) and ``adv (M,)``
            (the joint advantage ``½(Â_rot + Â_trans)``, before normalisation).
        critic: The critic's states: ``obj``, ``x``, ``t`` and ``target (M', 2)`` (rotation and
            translation value targets).
        old_values: The critic's values ``(M', 2)`` of those states when they were drawn.
        feature: Encoder features ``(B, F)`` of the batch's clouds.
        stats: Rewards and final errors of the rollout, for the logs.
    """

    actor: dict[str, Tensor]
    critic: dict[str, Tensor]
    old_values: Tensor
    feature: Tensor
    stats: dict[str, float] = field(default_factory=dict)


class Exploration:
    """Base class of exploration strategies."""

    advantages_read_critic = False

    def check(self, settings: Any) -> None:
        """Refuse settings this strategy cannot work with (``ValueError`` naming the setting)."""

    def rollout(self, model: Any, batch: Mapping[str, Any], settings: Any,
                generator: torch.Generator | None = None) -> Rollout:
        """Trajectories of ``model``'s policy on ``batch`` (``points``, ``R``, ``t``, ``category``)
        with the settings ``settings`` (:class:`rfmpose.training.settings.PPOSettings`)."""
        raise NotImplementedError


@torch.no_grad()
def simulate(model: Any, batch: Mapping[str, Any], x: Tensor, settings: Any, noisy_step: Tensor | None = None,
             every_value: bool = False, generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """Run the MDP for ``H = settings.rollout_steps`` steps from the states ``x (B, K, D)``.

    Args:
        model: The :class:`~rfmpose.models.pose_model.PoseModel` (with a critic).
        batch: The objects and their ground truth.
        x: Start states.
        settings: PPO settings (``sigma`` and ``sigma_start``, ``rollout_steps``, the reward's τ and b).
        noisy_step: ``(B, K)`` the one step at which each trajectory draws its action (its other
            actions are the policy mean); None: every action is drawn.
        every_value: Evaluate the critic at every state (else only at ``s_{H−1}``).
        generator: Torch generator of the action noise.

    Returns:
        Per-step tensors ``(B, K, H, ...)``: ``x``, ``t``, ``a``, ``logp``, ``r_rot``, ``r_trans``;
        ``values (B, K, H or 1, 2)``; ``feature (B, F)``; ``final_rot_err``, ``final_trans_err``.
    """
    points, s, h = batch["points"], settings, int(settings.rollout_steps)
    feature = model.encoder(points)
    cond, centroid = model.velocity.condition(feature), points.mean(1)
    ctx, symmetric = model.critic_context(feature, points), symmetric_for(batch)
    steps: dict[str, list[Tensor]] = {key: [] for key in ("x", "t", "a", "logp", "r_rot", "r_trans", "values")}
    for step in range(h):
        t_h = step / h
        mu = model.velocity.velocity(x, t_h, cond)
        noise = torch.randn(mu.shape, generator=generator, dtype=mu.dtype).to(mu.device)
        if noisy_step is not None:
            noise = noise * (noisy_step == step)[..., None].to(noise.dtype)
        sigma = action_sigma(s, t_h)
        a = mu + sigma * noise
        steps["x"].append(x)
        steps["t"].append(torch.full(x.shape[:2], t_h, dtype=x.dtype, device=x.device))
        steps["a"].append(a)
        steps["logp"].append(gaussian_log_prob(a, mu, sigma))
        if every_value or step == h - 1:
            steps["values"].append(model.critic_values(x, t_h, ctx))
        x = x + a / h
        x_hat = x + (1.0 - (step + 1) / h) * a
        rot_err, trans_err = vector_pose_errors(model.pose, x_hat, centroid, batch["R"], batch["t"], symmetric)
        r_rot, r_trans = step_rewards(rot_err, trans_err, s.tau_rot_deg, s.tau_trans_cm, s.reward_bonus)
        steps["r_rot"].append(r_rot)
        steps["r_trans"].append(r_trans)
    out = {key: torch.stack(value, 2) for key, value in steps.items()}
    out.update(feature=feature, final_rot_err=rot_err, final_trans_err=trans_err)
    return out


def rollout_stats(sim: Mapping[str, Tensor]) -> dict[str, float]:
    """Mean rewards and median final errors of a :func:`simulate` result."""
    return {
        "reward_rot": float(sim["r_rot"].mean()),
        "reward_trans": float(sim["r_trans"].mean()),
        "final_reward_rot": float(sim["r_rot"][..., -1].mean()),
        "final_reward_trans": float(sim["r_trans"][..., -1].mean()),
        "final_rot_err_deg": float(sim["final_rot_err"].median()),
        "final_trans_err_cm": float(sim["final_trans_err"].median()),
    }


def _flat(value: Tensor, n: int) -> Tensor:
    return value.reshape(n, *value.shape[3:])


@register("exploration", "one_step")
class OneStepExploration(Exploration):
    """Noise at one step: the rollouts stay on the noise-free path that inference runs.

    Each group of ``rollouts_per_object`` trajectories shares a prior draw and follows the policy
    mean except at one random step, where each draws its action; the actor learns from that step
    alone, with the group's mean return from it as the baseline (no critic needed), so return
    differences within a group come from the one action. The critic learns the states
    ``s_{H−1}`` it ranks candidates at, whose return is the last step's reward. A subclass
    changes what the actor learns by overriding :meth:`advantages`.
    """

    name = "one_step"

    def check(self, settings):
        """A group baseline needs two trajectories or more per group."""
        if int(settings.rollouts_per_object) < 2:
            raise ValueError(f"ppo.exploration={self.name} needs ppo.rollouts_per_object >= 2 (a group baseline), "
                             f"got {settings.rollouts_per_object}")

    def advantages(self, model: Any, batch: Mapping[str, Any], sim: Mapping[str, Tensor], noisy: Tensor,
                   settings: Any) -> tuple[Tensor, dict[str, float]]:
        """Joint advantages ``(B, G·K')`` of the trajectories of :func:`simulate` whose noisy steps
        are ``noisy (B, G·K')``: the return from the noisy step minus the group's mean; and any
        statistics for the logs."""
        b, k = noisy.shape
        bi, ki = torch.arange(b, device=noisy.device)[:, None], torch.arange(k, device=noisy.device)[None, :]
        to_go = lambda r: r.flip(-1).cumsum(-1).flip(-1)[bi, ki, noisy]  # noqa: E731
        group = int(settings.rollouts_per_object)
        return 0.5 * (group_advantages(to_go(sim["r_rot"]), group) + group_advantages(to_go(sim["r_trans"]), group)), {}

    def rollout(self, model, batch, settings, generator=None):
        """``groups_per_object × rollouts_per_object`` trajectories per object."""
        points, s = batch["points"], settings
        b, group, h, d = points.shape[0], int(s.rollouts_per_object), int(s.rollout_steps), model.pose.dim
        groups = int(s.groups_per_object)
        x = torch.randn(b, groups, d, generator=generator, dtype=points.dtype).to(points.device)
        noisy = torch.randint(0, h, (b, groups), generator=generator).to(points.device)
        x, noisy = x.repeat_interleave(group, dim=1), noisy.repeat_interleave(group, dim=1)
        sim = simulate(model, batch, x, s, noisy_step=noisy, generator=generator)
        adv, extra = self.advantages(model, batch, sim, noisy, s)
        k = groups * group
        bi, ki = torch.arange(b, device=x.device)[:, None], torch.arange(k, device=x.device)[None, :]
        obj = torch.arange(b, device=x.device).repeat_interleave(k)
        actor = {"obj": obj, "adv": adv.reshape(-1), "logp": sim["logp"][bi, ki, noisy].reshape(-1)}
        for key in ("x", "t", "a"):
            actor[key] = sim[key][bi, ki, noisy].reshape(b * k, *sim[key].shape[3:])
        values = sim["values"][:, :, -1].reshape(-1, 2)
        reward = torch.stack([sim["r_rot"][..., -1], sim["r_trans"][..., -1]], -1).reshape(-1, 2)
        target = reward if s.value_target == "return" else reward - values
        critic = {"obj": obj, "x": sim["x"][:, :, -1].reshape(b * k, d), "t": sim["t"][:, :, -1].reshape(-1),
                  "target": target}
        return Rollout(actor, critic, values, sim["feature"], {**rollout_stats(sim), **extra})


@register("exploration", "every_step")
class EveryStepExploration(Exploration):
    """The paper's form: every action drawn from the Gaussian, per-head GAE advantages.

    The critic learns every state (GAE reads its value at each), so the recipe lets it warm up
    for ``critic_warmup_updates`` updates before the actor moves.
    """

    advantages_read_critic = True

    def rollout(self, model, batch, settings, generator=None):
        """``rollouts_per_object`` trajectories per object; every transition trains the actor."""
        points, s = batch["points"], settings
        b, k, h, d = points.shape[0], int(s.rollouts_per_object), int(s.rollout_steps), model.pose.dim
        x = torch.randn(b, k, d, generator=generator, dtype=points.dtype).to(points.device)
        sim = simulate(model, batch, x, s, every_value=True, generator=generator)
        values = sim["values"]
        adv_rot, ret_rot = gae(sim["r_rot"], values[..., 0], s.gae_lambda)
        adv_trans, ret_trans = gae(sim["r_trans"], values[..., 1], s.gae_lambda)
        n = b * k * h
        obj = torch.arange(b, device=x.device)[:, None, None].expand(b, k, h).reshape(n)
        states = {"obj": obj, "x": _flat(sim["x"], n), "t": sim["t"].reshape(n)}
        actor = {**states, "a": _flat(sim["a"], n), "logp": sim["logp"].reshape(n),
                 "adv": (0.5 * (adv_rot + adv_trans)).reshape(n)}
        targets = (ret_rot, ret_trans) if s.value_target == "return" else (adv_rot, adv_trans)
        critic = {**states, "target": torch.stack(targets, -1).reshape(n, 2)}
        return Rollout(actor, critic, values.reshape(n, 2), sim["feature"], rollout_stats(sim))
