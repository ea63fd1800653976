"""The pieces of PPO's arithmetic: rewards, log-probabilities, advantages and diagnostics."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from rfmpose.geometry import rotations as rot
from rfmpose.metrics.errors import symmetric_mask

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def gaussian_log_prob(action: Tensor, mean: Tensor, sigma: float | Tensor) -> Tensor:
    """Mean over the last dimension of the log-density of ``N(mean, σ² I)``, in float32 (a sum
    over dimensions would turn small mean shifts into ratios far outside the clip range).
    ``sigma`` is a number or a tensor of one σ per action (``action``'s shape without its last
    dimension)."""
    sigma = torch.as_tensor(sigma, dtype=torch.float32, device=action.device)[..., None]
    z = (action.float() - mean.float()) / sigma
    return (-0.5 * z.square() - torch.log(sigma) - _LOG_SQRT_2PI).mean(-1)


def action_sigma(settings: Any, t: float | Tensor) -> float | Tensor:
    """σ of the actions drawn at flow time ``t``: ``ppo.sigma``, or with ``ppo.sigma_start`` set,
    ``sigma_start`` at ``t = 0`` falling linearly to ``sigma`` at ``t = 1``."""
    if settings.sigma_start is None:
        return settings.sigma
    return settings.sigma + (settings.sigma_start - settings.sigma) * (1.0 - t)


def step_rewards(rot_err_deg: Tensor, trans_err_cm: Tensor, tau_rot_deg: float, tau_trans_cm: float,
                 bonus: float) -> tuple[Tensor, Tensor]:
    """Per-step rewards ``exp(−e/τ) + b·1[e < τ]`` for rotation and translation errors."""
    r_rot = torch.exp(-rot_err_deg / tau_rot_deg) + bonus * (rot_err_deg < tau_rot_deg).to(rot_err_deg.dtype)
    r_trans = torch.exp(-trans_err_cm / tau_trans_cm) + bonus * (trans_err_cm < tau_trans_cm).to(trans_err_cm.dtype)
    return r_rot, r_trans


def gae(rewards: Tensor, values: Tensor, lam: float) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimation with no discount (γ = 1) and ``V(s_H) = 0``.

    Args:
        rewards: ``(..., H)`` reward of each step.
        values: ``(..., H)`` critic values ``V(s_h)`` of the states the steps start from.
        lam: λ.

    Returns:
        ``(advantages, returns)``, each ``(..., H)``, with ``returns = advantages + values``.
    """
    next_values = torch.cat([values[..., 1:], torch.zeros_like(values[..., :1])], dim=-1)
    deltas = rewards + next_values - values
    adv = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[..., 0])
    for i in reversed(range(rewards.shape[-1])):
        running = deltas[..., i] + lam * running
        adv[..., i] = running
    return adv, adv + values


def group_advantages(returns: Tensor, group_size: int) -> Tensor:
    """Returns ``(B, G·K')`` minus the mean return of their group of ``group_size`` adjacent
    trajectories; each group's advantages sum to zero."""
    b, n = returns.shape
    grouped = returns.view(b, n // group_size, group_size)
    return (grouped - grouped.mean(-1, keepdim=True)).view(b, n)


def explained_variance(pred: Tensor, target: Tensor) -> float:
    """``1 − Var(target − pred) / Var(target)`` (NaN when the target is constant)."""
    var = target.var()
    if var <= 0:
        return float("nan")
    return float(1.0 - (target - pred).var() / var)


def symmetric_for(batch: Mapping[str, Any]) -> Tensor:
    """Per-object flag: measure rotation about y only (symmetric class or hidden handle)."""
    category = torch.as_tensor(batch["category"])
    handle = batch.get("handle_visible", torch.ones_like(category, dtype=torch.bool))
    return symmetric_mask(category, handle).to(batch["points"].device)


def vector_pose_errors(pose: Any, x: Tensor, centroid: Tensor, gt_R: Tensor, gt_t: Tensor,
                symmetric: Tensor) -> tuple[Tensor, Tensor]:
    """Rotation (°, symmetry-aware) and translation (cm) errors of pose vectors ``x (B, K, D)``
    decoded by the parameterisation ``pose`` about the clouds' centroids ``(B, 3)``."""
    R, t = pose.decode(x, centroid[:, None])
    k = x.shape[1]
    rot_err = torch.rad2deg(rot.rotation_error(R, gt_R[:, None].expand(-1, k, 3, 3), symmetric[:, None].expand(-1, k)))
    return rot_err, (t - gt_t[:, None]).norm(dim=-1) * 100.0
