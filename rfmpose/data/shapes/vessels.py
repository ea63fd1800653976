"""Bottle, bowl and can families beyond ``classic``.

NOCS frame: y up, the symmetry axis of the body on y. Bottles: wine, beer, flat jugs with an
offset spout and a handle, pump bottles. Bowls: wide salad bowls, deep footed bowls, rimmed
soup bowls. Cans: drink cans, food tins, ribbed tins.
"""

from __future__ import annotations

import math

import numpy as np

from rfmpose.data.primitives import Part, box, cylinder, lathe, rot_y, scale, smoothstep, transform, tube

Built = tuple[list[Part], list[int], dict]


# -- bottles ----------------------------------------------------------------------------------
def _bottle_profile(h: float, r: float, body: float, shoulder: float, neck_r: float,
                    lip: float) -> list[tuple[float, float]]:
    """A bottle's outer profile: a base chamfer, a straight body, a smooth shoulder, a neck."""
    hb, hs = h * body, h * shoulder
    prof = [(0.0, 0.0), (r * 0.9, 0.0), (r, 0.006), (r, hb)]
    prof += [(r + (neck_r - r) * smoothstep(s), hb + s * hs) for s in np.linspace(0.15, 1.0, 7)]
    return prof + [(neck_r, h - lip), (neck_r * 1.15, h - lip), (neck_r * 1.15, h), (0.0, h)]


def _necked_bottle(rng: np.random.Generator, height, radius, body, shoulder, neck, lip: float) -> Built:
    """A bottle of :func:`_bottle_profile` with its parameters drawn from the given ranges."""
    p = {"height": rng.uniform(*height), "body_radius": rng.uniform(*radius), "body_fraction": rng.uniform(*body),
         "shoulder_fraction": rng.uniform(*shoulder), "neck_radius": rng.uniform(*neck)}
    prof = _bottle_profile(p["height"], p["body_radius"], p["body_fraction"], p["shoulder_fraction"],
                           p["neck_radius"], lip)
    return [lathe(prof)], [0], p


def wine_bottle(rng: np.random.Generator) -> Built:
    """A tall bottle with a long neck (wine, spirits, oil)."""
    return _necked_bottle(rng, (0.24, 0.32), (0.033, 0.045), (0.5, 0.65), (0.06, 0.16), (0.011, 0.016), 0.012)


def beer_bottle(rng: np.random.Generator) -> Built:
    """A short, narrow bottle with a long tapered shoulder (beer, soda)."""
    return _necked_bottle(rng, (0.17, 0.25), (0.027, 0.034), (0.45, 0.6), (0.2, 0.32), (0.01, 0.013), 0.008)


def jug_bottle(rng: np.random.Generator) -> Built:
    """A flat jug: an oval body, a spout off its axis towards +x, a handle loop on −x."""
    p = {"height": rng.uniform(0.18, 0.3), "body_radius": rng.uniform(0.045, 0.07),
         "flatness": rng.uniform(0.45, 0.8), "spout_radius": rng.uniform(0.012, 0.018),
         "spout_offset": rng.uniform(0.35, 0.6), "handle_thickness": rng.uniform(0.006, 0.01)}
    h, r = p["height"], p["body_radius"]
    hb = h * 0.82
    prof = [(0.0, 0.0), (r * 0.92, 0.0), (r, 0.008), (r, hb * 0.8), (r * 0.8, hb * 0.95), (r * 0.5, hb), (0.0, hb)]
    body = scale(lathe(prof), (1.0, 1.0, p["flatness"]))
    sx = r * p["spout_offset"]
    spout = transform(cylinder(p["spout_radius"], h - hb + 0.01), None, (sx, (h + hb) / 2 - 0.005, 0.0))
    a = np.linspace(0.0, math.pi, 20)
    hx, hy = -r * 0.45, hb * 0.98
    handle = tube(np.stack([hx - r * 0.85 * np.sin(a), hy - 0.35 * hb * (1 - np.cos(a)) / 2, 0 * a], 1),
                  p["handle_thickness"])
    return [body, spout, handle], [0, 0, 0], p


def pump_bottle(rng: np.random.Generator) -> Built:
    """A pump bottle (soap, lotion): a round or oval body, a collar, and a pump head whose
    nozzle points sideways."""
    p = {"height": rng.uniform(0.15, 0.24), "body_radius": rng.uniform(0.028, 0.045),
         "flatness": rng.uniform(0.6, 1.0), "head_fraction": rng.uniform(0.2, 0.3),
         "nozzle_length": rng.uniform(0.02, 0.04), "nozzle_azimuth": rng.uniform(0.0, 2 * math.pi)}
    h, r = p["height"], p["body_radius"]
    hb = h * (1 - p["head_fraction"])
    prof = [(0.0, 0.0), (r * 0.9, 0.0), (r, 0.006), (r, hb * 0.9), (r * 0.6, hb), (0.0, hb)]
    body = scale(lathe(prof), (1.0, 1.0, p["flatness"]))
    hp = h - hb
    collar = transform(cylinder(r * 0.45, hp * 0.3), None, (0.0, hb + hp * 0.15, 0.0))
    stem = transform(cylinder(0.005, hp * 0.5), None, (0.0, hb + hp * 0.5, 0.0))
    head_h = hp * 0.25
    head = box((p["nozzle_length"] + 0.015, head_h, 0.016), (p["nozzle_length"] / 2, h - head_h / 2, 0.0))
    head = transform(head, rot_y(p["nozzle_azimuth"]))
    return [body, collar, stem, head], [0, 0, 0, 0], p


# -- bowls ------------------------------------------------------------------------------------
def _bowl_shell(R: float, H: float, wall: float, foot: float, curvature: float,
                rim: float = 0.0, foot_ring: float = 0.0) -> Part:
    """A lathed bowl: outer wall from the foot radius to ``R`` (a cone–quarter-circle blend),
    an optional flat rim flange of width ``rim`` and foot ring of height ``foot_ring``."""
    s = np.linspace(0.0, 1.0, 12)
    rf = R * foot
    r_out = rf + (R - rf) * (curvature * np.sin(s * math.pi / 2) + (1 - curvature) * s)
    y_out = foot_ring + (H - foot_ring) * s
    prof = [(0.0, foot_ring)]
    if foot_ring:
        prof += [(rf * 0.9, foot_ring), (rf * 0.9, 0.0), (rf, 0.0)]
    prof += list(zip(r_out, y_out))
    if rim:
        prof += [(R + rim, H + wall * 0.2), (R + rim, H + wall), (R - wall * 0.5, H + wall)]
    else:
        prof.append((R - wall * 0.5, H + wall * 0.3))
    prof += [(ro - wall, min(yo + wall, H)) for ro, yo in zip(r_out[::-1], y_out[::-1])]
    return lathe(prof + [(0.0, foot_ring + wall)])


def _plain_bowl(rng: np.random.Generator, width, height_ratio, foot_ratio, wall, curvature) -> Built:
    """A bowl of :func:`_bowl_shell` without rim or foot ring, its parameters drawn from the ranges."""
    p = {"width": rng.uniform(*width), "height_ratio": rng.uniform(*height_ratio),
         "foot_ratio": rng.uniform(*foot_ratio), "wall": rng.uniform(*wall), "curvature": rng.uniform(*curvature)}
    R = p["width"] / 2
    return [_bowl_shell(R, p["width"] * p["height_ratio"], p["wall"], p["foot_ratio"], p["curvature"])], [0], p


def salad_bowl(rng: np.random.Generator) -> Built:
    """A wide, shallow bowl (salad, serving): 20–30 cm across."""
    return _plain_bowl(rng, (0.2, 0.3), (0.25, 0.4), (0.3, 0.45), (0.003, 0.008), (0.6, 1.0))


def footed_bowl(rng: np.random.Generator) -> Built:
    """A deep bowl on a foot ring (cereal, noodle, rice)."""
    p = {"width": rng.uniform(0.11, 0.18), "height_ratio": rng.uniform(0.42, 0.6),
         "foot_ratio": rng.uniform(0.35, 0.5), "wall": rng.uniform(0.003, 0.006),
         "curvature": rng.uniform(0.3, 0.9), "foot_height": rng.uniform(0.005, 0.012)}
    R = p["width"] / 2
    shell = _bowl_shell(R, p["width"] * p["height_ratio"], p["wall"], p["foot_ratio"], p["curvature"],
                        foot_ring=p["foot_height"])
    return [shell], [0], p


def rimmed_bowl(rng: np.random.Generator) -> Built:
    """A shallow soup bowl with a flat rim flange."""
    p = {"width": rng.uniform(0.16, 0.26), "height_ratio": rng.uniform(0.18, 0.32),
         "rim_ratio": rng.uniform(0.1, 0.2), "foot_ratio": rng.uniform(0.35, 0.5),
         "wall": rng.uniform(0.003, 0.006), "curvature": rng.uniform(0.5, 1.0)}
    outer = p["width"] / 2
    rim = outer * p["rim_ratio"]
    shell = _bowl_shell(outer - rim, p["width"] * p["height_ratio"], p["wall"], p["foot_ratio"],
                        p["curvature"], rim=rim)
    return [shell], [0], p


# -- cans -------------------------------------------------------------------------------------
def drink_can(rng: np.random.Generator) -> Built:
    """A drink can: slim or standard, a necked top and a domed, tapered bottom."""
    p = {"width": rng.uniform(0.052, 0.068), "height": rng.uniform(0.11, 0.17),
         "neck_fraction": rng.uniform(0.06, 0.12), "neck_ratio": rng.uniform(0.78, 0.9)}
    r, h = p["width"] / 2, p["height"]
    rn, hn = r * p["neck_ratio"], h * p["neck_fraction"]
    prof = [(0.0, 0.004), (r * 0.7, 0.0), (r * 0.95, 0.004), (r, 0.012), (r, h - hn),
            (rn, h - 0.003), (rn * 1.02, h), (rn * 0.92, h), (rn * 0.9, h - 0.004), (0.0, h - 0.004)]
    return [lathe(prof)], [0], p


def _tin_profile(r: float, h: float, rim: float, ribs: int, rib_depth: float) -> list[tuple[float, float]]:
    """A food tin's profile: rolled rims at both ends, ``ribs`` grooves of ``rib_depth`` between."""
    prof = [(0.0, rim * 0.5), (r - rim, 0.0), (r + rim * 0.3, rim * 0.6), (r, rim * 1.5)]
    ys = np.linspace(rim * 1.5, h - rim * 1.5, max(8, 6 * ribs + 2))
    groove = np.sin(np.linspace(0.0, math.pi * ribs, len(ys))) ** 2 if ribs else np.zeros(len(ys))
    prof += [(r - rib_depth * g, y) for g, y in zip(groove[1:-1], ys[1:-1])]
    return prof + [(r, h - rim * 1.5), (r + rim * 0.3, h - rim * 0.6), (r - rim, h), (r - rim * 1.5, h - rim), (0.0, h - rim)]


def food_tin(rng: np.random.Generator) -> Built:
    """A food tin, squat (tuna) to tall (soup), with rolled rims."""
    p = {"width": rng.uniform(0.065, 0.1), "height": rng.uniform(0.04, 0.12),
         "rim": rng.uniform(0.0015, 0.003)}
    return [lathe(_tin_profile(p["width"] / 2, p["height"], p["rim"], 0, 0.0))], [0], p


def ribbed_tin(rng: np.random.Generator) -> Built:
    """A tin with grooves around its body (ribs) and rolled rims."""
    p = {"width": rng.uniform(0.07, 0.105), "height": rng.uniform(0.08, 0.14),
         "rim": rng.uniform(0.0015, 0.003), "ribs": float(rng.integers(2, 7)),
         "rib_depth": rng.uniform(0.001, 0.003)}
    prof = _tin_profile(p["width"] / 2, p["height"], p["rim"], int(p["ribs"]), p["rib_depth"])
    return [lathe(prof)], [0], p


# -- calibration-only styles (no training or validation world draws them) ---------------------
def sauce_bottle(rng: np.random.Generator) -> Built:
    """A squeeze bottle (sauce, dressing): a wide body that narrows into a conical cap with a
    small flat tip."""
    p = {"height": rng.uniform(0.16, 0.24), "body_radius": rng.uniform(0.03, 0.042),
         "cap_fraction": rng.uniform(0.18, 0.3), "waist": rng.uniform(0.8, 0.97)}
    h, r = p["height"], p["body_radius"]
    hb = h * (1 - p["cap_fraction"])
    prof = [(0.0, 0.0), (r * 0.92, 0.0), (r, 0.006), (r * p["waist"], hb * 0.5), (r, hb * 0.92),
            (r * 0.92, hb), (r * 0.85, hb + 0.004), (r * 0.2, h - 0.006), (r * 0.12, h), (0.0, h)]
    return [lathe(prof)], [0], p


def deep_bowl(rng: np.random.Generator) -> Built:
    """A deep, steep bowl (ramen, mixing): nearly straight walls, as deep as half its width or more."""
    return _plain_bowl(rng, (0.13, 0.22), (0.5, 0.7), (0.55, 0.75), (0.003, 0.007), (0.0, 0.35))


def paint_can(rng: np.random.Generator) -> Built:
    """A paint can: a wide, squat body, a raised lid rim and a rolled bottom rim."""
    p = {"width": rng.uniform(0.1, 0.17), "height_ratio": rng.uniform(0.75, 1.1),
         "rim": rng.uniform(0.003, 0.006)}
    r, h, rim = p["width"] / 2, p["width"] * p["height_ratio"], p["rim"]
    prof = [(0.0, rim * 0.5), (r - rim, 0.0), (r, rim), (r, h - rim * 2), (r + rim * 0.4, h - rim),
            (r - rim * 0.5, h), (r - rim * 1.5, h - rim * 0.8), (0.0, h - rim * 0.8)]
    return [lathe(prof)], [0], p
