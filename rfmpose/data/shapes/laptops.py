"""Laptop families beyond ``classic``: thin ultrabooks, thick notebooks and wedge-shaped bases.

NOCS frame: the base lies on y = 0 with the keyboard facing +y, the hinge runs along x at the
back (−z), and the lid rises behind it, opened by ``opening_deg`` from closed (90°: upright).
"""

from __future__ import annotations

import math

import numpy as np

from rfmpose.data.primitives import Part, box, cylinder, extrude, rot_x, rounded_rect, transform

Built = tuple[list[Part], list[int], dict]

#: Turns the xy plane of an extruded footprint into the xz plane (extrusion along y).
_XY_TO_XZ = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)


def _slab(w: float, d: float, thickness: float, corner: float) -> Part:
    """A slab ``w × thickness × d`` with rounded corners in its footprint, on y ∈ [0, thickness]."""
    v, f = extrude(rounded_rect(w, d, corner), 0.0, thickness)
    return v @ _XY_TO_XZ.T, f


def _lid(w: float, d_lid: float, thickness: float, corner: float, opening_deg: float,
         hinge_y: float, hinge_z: float, bezel: float) -> list[Part]:
    """The lid (and a display panel inset by ``bezel``) hinged at ``(hinge_y, hinge_z)``."""
    lid = _slab(w, d_lid, thickness, corner)
    lid = (lid[0] + np.array([0.0, 0.0, d_lid / 2]), lid[1])  # closed: from the hinge along +z
    panel = box((w - 2 * bezel, 0.0015, d_lid - 2 * bezel), (0.0, -0.0005, d_lid / 2))
    rot = rot_x(-math.radians(opening_deg))
    return [transform(part, rot, (0.0, hinge_y, hinge_z)) for part in (lid, panel)]


def _keyboard(w: float, d: float, top: float, z_centre: float) -> Part:
    return box((w * 0.82, 0.0015, d * 0.42), (0.0, top + 0.0005, z_centre))


def thin_laptop(rng: np.random.Generator) -> Built:
    """An ultrabook: a thin base and lid with rounded corners, a lid opened 70–135°."""
    p = {
        "width": rng.uniform(0.27, 0.36),
        "depth_ratio": rng.uniform(0.62, 0.72),
        "base_thickness": rng.uniform(0.009, 0.016),
        "screen_thickness": rng.uniform(0.003, 0.006),
        "opening_deg": rng.uniform(70.0, 135.0),
        "corner": rng.uniform(0.004, 0.015),
        "bezel": rng.uniform(0.004, 0.012),
    }
    w, d, tb = p["width"], p["width"] * p["depth_ratio"], p["base_thickness"]
    parts = [_slab(w, d, tb, p["corner"]), _keyboard(w, d, tb, -d * 0.08)]
    parts += _lid(w, d, p["screen_thickness"], p["corner"], p["opening_deg"], tb, -d / 2, p["bezel"])
    return parts, [0] * len(parts), p


def thick_laptop(rng: np.random.Generator) -> Built:
    """A thick notebook: a deep base, a hinge barrel at the back, a lid opened 80–125°."""
    p = {
        "width": rng.uniform(0.32, 0.42),
        "depth_ratio": rng.uniform(0.65, 0.76),
        "base_thickness": rng.uniform(0.022, 0.036),
        "screen_thickness": rng.uniform(0.007, 0.013),
        "opening_deg": rng.uniform(80.0, 125.0),
        "corner": rng.uniform(0.002, 0.01),
        "bezel": rng.uniform(0.008, 0.02),
        "lid_ratio": rng.uniform(0.85, 0.97),  # the lid is shallower than the base
    }
    w, d, tb = p["width"], p["width"] * p["depth_ratio"], p["base_thickness"]
    ts = p["screen_thickness"]
    parts = [_slab(w, d, tb, p["corner"]), _keyboard(w, d, tb, -d * 0.05)]
    parts.append(transform(cylinder(ts * 0.8, w * 0.7, 16), np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], float),
                           (0.0, tb, -d / 2 + ts * 0.8)))
    parts += _lid(w, d * p["lid_ratio"], ts, p["corner"], p["opening_deg"], tb, -d / 2 + ts * 0.8,
                  p["bezel"])
    return parts, [0] * len(parts), p


def wedge_laptop(rng: np.random.Generator) -> Built:
    """A wedge: the base thickens from front to back, a thin lid opened 90–135°."""
    p = {
        "width": rng.uniform(0.28, 0.38),
        "depth_ratio": rng.uniform(0.66, 0.78),
        "front_thickness": rng.uniform(0.006, 0.011),
        "back_thickness": rng.uniform(0.015, 0.024),
        "screen_thickness": rng.uniform(0.004, 0.007),
        "opening_deg": rng.uniform(90.0, 135.0),
        "bezel": rng.uniform(0.005, 0.015),
    }
    w, d = p["width"], p["width"] * p["depth_ratio"]
    tf, tk = p["front_thickness"], p["back_thickness"]
    side = np.array([[d / 2, 0.0], [d / 2, tf], [-d / 2, tk], [-d / 2, 0.0]])[::-1]  # (z, y), convex
    v, f = extrude(side, -w / 2, w / 2)  # (z, y, x)
    base = (v[:, [2, 1, 0]], f[:, ::-1].copy())
    parts = [base, _keyboard(w, d, (tf + tk) / 2, 0.0)]
    parts += _lid(w, d, p["screen_thickness"], 0.004, p["opening_deg"], tk, -d / 2, p["bezel"])
    return parts, [0] * len(parts), p


def gaming_laptop(rng: np.random.Generator) -> Built:
    """A gaming notebook (calibration-only style): a thick base that extends behind the hinge
    (a vent block), a thick lid opened 80–130° from a hinge set forward of the back."""
    p = {
        "width": rng.uniform(0.34, 0.42),
        "depth_ratio": rng.uniform(0.68, 0.8),
        "base_thickness": rng.uniform(0.022, 0.032),
        "screen_thickness": rng.uniform(0.008, 0.014),
        "opening_deg": rng.uniform(80.0, 130.0),
        "vent_fraction": rng.uniform(0.08, 0.16),
        "bezel": rng.uniform(0.005, 0.015),
    }
    w, d, tb = p["width"], p["width"] * p["depth_ratio"], p["base_thickness"]
    vent = d * p["vent_fraction"]
    hinge_z = -d / 2 + vent
    parts = [_slab(w, d, tb, 0.006), _keyboard(w, d, tb, vent / 2 - d * 0.02)]
    parts.append(box((w * 0.9, tb * 1.1, vent * 0.9), (0.0, tb * 0.55, -d / 2 + vent * 0.45)))
    parts += _lid(w, d - vent, p["screen_thickness"], 0.006, p["opening_deg"], tb, hinge_z, p["bezel"])
    return parts, [0] * len(parts), p
