"""Integrators: exact where their order says so, on linear-in-time fields."""

from __future__ import annotations

import pytest
import torch

from rfmpose import registry

NAMES = ["euler", "midpoint", "heun"]


@pytest.mark.parametrize("name", NAMES)
def test_exact_on_constant_velocity(name):
    # dx/dt = c: every scheme is exact at any step count (straight flow-matching paths).
    integ = registry.build("integrator", {"name": name})
    x0 = torch.randn(4, 5, 9, dtype=torch.float64)
    c = torch.randn(9, dtype=torch.float64)
    for steps in (1, 3, 20):
        x1 = integ(lambda x, t: c.expand_as(x), x0, steps=steps)
        assert torch.allclose(x1, x0 + c, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_exact_on_straight_path_to_target(name):
    # The exact CFM field of a single data point x1: v(x, t) = (x1 - x) / (1 - t).
    # Its flow from any x0 is the straight line, so Euler is exact; this also checks t.
    integ = registry.build("integrator", {"name": name})
    x0 = torch.randn(3, 9, dtype=torch.float64)
    target = torch.randn(3, 9, dtype=torch.float64)
    out = integ(lambda x, t: (target - x) / (1 - t[..., None]), x0, steps=4, t1=0.75)
    assert torch.allclose(out, 0.25 * x0 + 0.75 * target, atol=1e-12)


@pytest.mark.parametrize("name", ["midpoint", "heun"])
def test_second_order_exact_on_field_linear_in_t(name):
    # dx/dt = a + b t: x(1) = x0 + a + b/2. Second-order schemes are exact; Euler is not.
    a, b = torch.tensor([1.0, -2.0], dtype=torch.float64), torch.tensor([3.0, 0.5], dtype=torch.float64)
    x0 = torch.zeros(2, dtype=torch.float64)

    def field(x, t):
        return a + b * t[..., None]

    exact = x0 + a + b / 2
    out = registry.build("integrator", name)(field, x0[None], steps=2)
    assert torch.allclose(out[0], exact, atol=1e-12)
    euler = registry.build("integrator", "euler")(field, x0[None], steps=2)
    assert not torch.allclose(euler[0], exact, atol=1e-3)
    assert torch.allclose(euler[0], x0 + a + b / 4, atol=1e-12)  # left Riemann sum


@pytest.mark.parametrize("name", NAMES)
def test_time_grid_and_path(name):
    seen = []
    integ = registry.build("integrator", {"name": name, "steps": 4})

    def field(x, t):
        seen.append(float(t.flatten()[0]))
        assert t.shape == x.shape[:-1]
        return torch.ones_like(x)

    path = integ(field, torch.zeros(2, 3), t0=0.2, t1=1.0, return_path=True)
    assert path.shape == (5, 2, 3)
    assert torch.allclose(path[-1], torch.full((2, 3), 0.8))
    assert min(seen) == pytest.approx(0.2) and max(seen) <= 1.0 + 1e-9
    if name == "euler":
        assert seen == pytest.approx([0.2, 0.4, 0.6, 0.8])


def test_rejects_zero_steps():
    with pytest.raises(ValueError):
        registry.build("integrator", {"name": "euler", "steps": 0})
