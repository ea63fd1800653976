"""Fixed-step ODE integrators for ``dx/dt = v(x, t)`` on ``t ∈ [t0, t1]``.

Interface: ``integrator(velocity_fn, x0, t0=0.0, t1=1.0, steps=H, return_path=False)`` where
``velocity_fn(x, t)`` takes ``x`` of shape ``(..., D)`` and a float tensor ``t`` of shape
``x.shape[:-1]`` and returns ``(..., D)``. With ``return_path`` the states at every grid time
``t_h = t0 + h·(t1 − t0)/H`` come back as ``(H + 1, ..., D)``. The built-in schemes pass ``t`` as
a broadcast view of one number (every stride 0: all states of a step are at one time), which
lets a velocity field embed the time once per step (:func:`rfmpose.models.networks.single_time`).
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from rfmpose.registry import register

VelocityFn = Callable[[Tensor, Tensor], Tensor]


class Integrator:
    """Base class: a fixed-step explicit scheme.

    Args:
        steps: Steps H of a call that gives none (None: every call must give its own; the
            sampler always does, with the inference H).
    """

    #: velocity evaluations per step
    evaluations_per_step = 1

    def __init__(self, steps: int | None = None) -> None:
        if steps is not None and steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        self.steps = None if steps is None else int(steps)

    def step(self, velocity_fn: VelocityFn, x: Tensor, t: float, dt: float) -> Tensor:
        """One step from ``x`` at time ``t`` to time ``t + dt``."""
        raise NotImplementedError

    def __call__(
        self,
        velocity_fn: VelocityFn,
        x0: Tensor,
        t0: float = 0.0,
        t1: float = 1.0,
        steps: int | None = None,
        return_path: bool = False,
    ) -> Tensor:
        """Integrate from ``t0`` to ``t1`` in ``steps`` equal steps."""
        if steps is None and self.steps is None:
            raise ValueError("no step count: pass steps=H (this integrator was built without a default)")
        n = self.steps if steps is None else int(steps)
        if n < 1:
            raise ValueError(f"steps must be >= 1, got {n}")
        dt = (t1 - t0) / n
        x = x0
        path = [x0] if return_path else None
        for h in range(n):
            x = self.step(velocity_fn, x, t0 + h * dt, dt)
            if path is not None:
                path.append(x)
        return torch.stack(path) if path is not None else x


def _time(x: Tensor, t: float) -> Tensor:
    return torch.full((), t, dtype=x.dtype, device=x.device).expand(x.shape[:-1])


@register("integrator", "euler")
class Euler(Integrator):
    """Forward Euler, the paper's sampler: ``x ← x + v(x, t)·dt``."""

    def step(self, velocity_fn, x, t, dt):
        """One Euler step."""
        return x + dt * velocity_fn(x, _time(x, t))


@register("integrator", "midpoint")
class Midpoint(Integrator):
    """Explicit midpoint (second order, two evaluations per step)."""

    evaluations_per_step = 2

    def step(self, velocity_fn, x, t, dt):
        """One midpoint step."""
        x_mid = x + 0.5 * dt * velocity_fn(x, _time(x, t))
        return x + dt * velocity_fn(x_mid, _time(x, t + 0.5 * dt))


@register("integrator", "heun")
class Heun(Integrator):
    """Heun's method (explicit trapezoid, second order, two evaluations per step)."""

    evaluations_per_step = 2

    def step(self, velocity_fn, x, t, dt):
        """One Heun step."""
        v0 = velocity_fn(x, _time(x, t))
        x_pred = x + dt * v0
        v1 = velocity_fn(x_pred, _time(x, t + dt))
        return x + 0.5 * dt * (v0 + v1)
