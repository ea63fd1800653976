"""Mug families beyond ``classic``: straight, tapered, barrel and conical bodies with C, D,
square and ring handles.

NOCS frame: y up (the body's axis), the handle in the xy plane pointing along +x (part id 1,
which the renderer counts for the handle's visibility). ``width`` is the largest body diameter,
handle excluded.
"""

from __future__ import annotations

import math

import numpy as np

from rfmpose.data.primitives import Part, lathe, tube

Built = tuple[list[Part], list[int], dict]

HANDLES = ("c", "d", "square", "ring")


def _body(radius_at, height: float, wall: float) -> tuple[Part, np.ndarray, np.ndarray]:
    """A lathed cup of outer radius ``radius_at(s)`` at height ``s·height``; also the outer
    profile ``(ys, rs)`` the handle attaches to."""
    s = np.linspace(0.0, 1.0, 12)
    ys, rs = s * height, np.array([radius_at(x) for x in s])
    prof = [(0.0, 0.0)] + list(zip(rs, ys))
    prof += [(r - wall, max(y, wall * 1.5)) for r, y in zip(rs[::-1], ys[::-1])] + [(0.0, wall * 1.5)]
    return lathe(prof), ys, rs


def _handle_path(kind: str, x_wall, y_top: float, y_bottom: float, reach: float) -> np.ndarray:
    """The handle's centre line ``(P, 3)`` in the xy plane, its ends at the wall (``x_wall(y)``)."""
    if kind == "ring":  # a closed loop touching the wall at its inner side
        r, yc = (y_top - y_bottom) / 2, (y_top + y_bottom) / 2
        a = np.linspace(0.0, 2 * math.pi, 33)
        return np.stack([x_wall(yc) + 0.85 * r + r * np.cos(a), yc + r * np.sin(a), 0 * a], 1)
    exponent = {"c": 1.0, "d": 0.45, "square": 0.2}[kind]  # smaller: squarer corners
    a = np.linspace(-math.pi / 2, math.pi / 2, 28)
    c, s = np.cos(a), np.sin(a)
    out = np.abs(c) ** exponent
    up = np.sign(s) * np.abs(s) ** exponent
    y = (y_top + y_bottom) / 2 + (y_top - y_bottom) / 2 * up
    return np.stack([x_wall(y) + reach * out, y, 0 * a], 1)


def _mug(rng: np.random.Generator, p: dict, radius_at, handles: tuple[str, ...]) -> Built:
    """A body from ``radius_at`` and a handle of a kind drawn from ``handles``."""
    p["handle_kind"] = float(HANDLES.index(handles[rng.integers(len(handles))]))
    p["handle_height"] = rng.uniform(0.45, 0.85) if p["handle_kind"] != 3 else rng.uniform(0.3, 0.45)
    p["handle_reach"] = rng.uniform(0.018, 0.04)
    p["handle_thickness"] = rng.uniform(0.0035, 0.008)
    p["handle_centre"] = rng.uniform(-0.08, 0.08)
    H, t = p["height"], p["wall"]
    body, ys, rs = _body(radius_at, H, t)
    hh = H * p["handle_height"]
    yc = (H - hh / 2 - 0.06 * H) if p["handle_kind"] == 3 else H / 2 + p["handle_centre"] * H
    y_top, y_bottom = min(yc + hh / 2, 0.95 * H), max(yc - hh / 2, 0.05 * H)

    def x_wall(y):
        return np.interp(y, ys, rs) - t * 0.5

    path = _handle_path(HANDLES[int(p["handle_kind"])], x_wall, y_top, y_bottom, p["handle_reach"])
    return [body, tube(path, p["handle_thickness"])], [0, 1], p


def _size(rng: np.random.Generator, width: tuple[float, float], height: tuple[float, float]) -> dict:
    return {"width": rng.uniform(*width), "height": rng.uniform(*height), "wall": rng.uniform(0.002, 0.008)}


def straight_mug(rng: np.random.Generator) -> Built:
    """A straight cylinder, squat to tall (latte), with a C or D handle."""
    p = _size(rng, (0.065, 0.1), (0.07, 0.13))
    R = p["width"] / 2
    return _mug(rng, p, lambda s: R, ("c", "d"))


def tapered_mug(rng: np.random.Generator) -> Built:
    """Narrower at the foot than at the rim (bottom radius 65–88 % of the rim's), with a C or a
    square handle."""
    p = _size(rng, (0.075, 0.11), (0.075, 0.12))
    p["taper"] = rng.uniform(0.65, 0.88)
    R = p["width"] / 2
    return _mug(rng, p, lambda s: R * (p["taper"] + (1 - p["taper"]) * s), ("c", "square"))


def barrel_mug(rng: np.random.Generator) -> Built:
    """A body bulging in its middle (up to 16 %), with a D or a ring handle."""
    p = _size(rng, (0.07, 0.105), (0.075, 0.12))
    p["bulge"] = rng.uniform(0.06, 0.16)
    R = p["width"] / 2 / (1 + p["bulge"])
    return _mug(rng, p, lambda s: R * (1 + p["bulge"] * math.sin(math.pi * s)), ("d", "ring"))


def conical_mug(rng: np.random.Generator) -> Built:
    """Wider at the foot than at the rim (a camp or travel mug), with a square or a C handle."""
    p = _size(rng, (0.075, 0.11), (0.075, 0.12))
    p["flare"] = rng.uniform(0.7, 0.9)  # rim radius / foot radius
    R = p["width"] / 2
    return _mug(rng, p, lambda s: R * (1 - (1 - p["flare"]) * s), ("square", "c"))


def cup_mug(rng: np.random.Generator) -> Built:
    """A tea or espresso cup (calibration-only style): short, flaring from a narrow foot to a
    wide rim, with a small C or ring handle."""
    p = _size(rng, (0.06, 0.095), (0.045, 0.07))
    p["foot"] = rng.uniform(0.55, 0.75)  # foot radius / rim radius
    R = p["width"] / 2
    return _mug(rng, p, lambda s: R * (p["foot"] + (1 - p["foot"]) * s ** 0.6), ("c", "ring"))
