"""The ``classic`` family of every category: the shapes of the default synthetic world.

These generators draw exactly the parameters (and so the shapes) that every world before shape
families drew; the default world and its test split are made of them alone.
"""

from __future__ import annotations

import math

import numpy as np

from rfmpose.data.primitives import Part, Y_TO_Z, box, cylinder, lathe, rot_x, smoothstep, transform, tube

Built = tuple[list[Part], list[int], dict]

def classic_bottle(rng: np.random.Generator) -> Built:
    """A round bottle: body with an optional waist, a smooth shoulder, a neck and a cap."""
    p = {
        "height": rng.uniform(0.15, 0.30),
        "body_radius": rng.uniform(0.028, 0.045),
        "body_fraction": rng.uniform(0.45, 0.65),
        "shoulder_fraction": rng.uniform(0.10, 0.22),
        "neck_radius_ratio": rng.uniform(0.28, 0.45),
        "cap_height": rng.uniform(0.015, 0.03),
        "waist": rng.uniform(0.0, 0.12),
    }
    p["body_radius"] = min(p["body_radius"], 0.25 * p["height"])
    h, r = p["height"], p["body_radius"]
    rn = r * p["neck_radius_ratio"]
    hb, hs = h * p["body_fraction"], h * p["shoulder_fraction"]
    hc = min(p["cap_height"], 0.1 * h)
    prof = [(0.0, 0.0), (r * 0.92, 0.0), (r, 0.006)]
    for s in np.linspace(0.1, 1.0, 6):  # body with an optional waist
        prof.append((r * (1 - p["waist"] * math.sin(math.pi * s)), 0.006 + s * (hb - 0.006)))
    for s in np.linspace(0.15, 1.0, 7):  # shoulder
        prof.append((r + (rn - r) * smoothstep(s), hb + s * hs))
    y_neck_top = h - hc
    prof += [(rn, y_neck_top), (rn * 1.12, y_neck_top), (rn * 1.12, h), (0.0, h)]
    return [lathe(prof)], [0], p


def classic_bowl(rng: np.random.Generator) -> Built:
    """An open bowl: a foot, a wall blending a cone and a quarter circle, a rounded rim."""
    p = {
        "width": rng.uniform(0.12, 0.20),
        "height_ratio": rng.uniform(0.35, 0.55),
        "foot_ratio": rng.uniform(0.35, 0.55),
        "wall": rng.uniform(0.003, 0.006),
        "curvature": rng.uniform(0.5, 1.0),
    }
    R, H, t = p["width"] / 2, p["width"] * p["height_ratio"], p["wall"]
    rf = R * p["foot_ratio"]
    s = np.linspace(0.0, 1.0, 10)
    # outer wall from the foot to the rim: a blend of a cone and a quarter circle
    r_out = rf + (R - rf) * (p["curvature"] * np.sin(s * math.pi / 2) + (1 - p["curvature"]) * s)
    y_out = H * s
    prof = [(0.0, 0.0)] + list(zip(r_out, y_out))
    prof.append((R - t * 0.5, H + t * 0.3))  # rounded rim
    prof += [(ro - t, min(yo + t, H)) for ro, yo in zip(r_out[::-1], y_out[::-1])]
    prof.append((0.0, t))
    return [lathe(prof)], [0], p


def classic_can(rng: np.random.Generator) -> Built:
    """A drink can: a straight body, a neck inset and a recessed lid."""
    p = {"width": rng.uniform(0.06, 0.075), "height": rng.uniform(0.10, 0.15),
         "neck": rng.uniform(0.004, 0.008), "lid_recess": rng.uniform(0.002, 0.005)}
    r, h, n = p["width"] / 2, p["height"], p["neck"]
    prof = [(0.0, 0.002), (r * 0.85, 0.0), (r, 0.006), (r, h - 2 * n), (r - n, h - 0.3 * n),
            (r - n, h), (r - 1.6 * n, h), (r - 1.6 * n, h - p["lid_recess"]), (0.0, h - p["lid_recess"])]
    return [lathe(prof)], [0], p


def classic_mug(rng: np.random.Generator) -> Built:
    """A slightly tapered cup with a C-shaped handle along +x."""
    p = {
        "width": rng.uniform(0.07, 0.10),
        "height": rng.uniform(0.075, 0.115),
        "wall": rng.uniform(0.003, 0.006),
        "taper": rng.uniform(0.85, 1.0),  # bottom radius / top radius
        "handle_height": rng.uniform(0.55, 0.8),  # of the body height
        "handle_reach": rng.uniform(0.022, 0.035),
        "handle_thickness": rng.uniform(0.004, 0.007),
    }
    R, H, t = p["width"] / 2, p["height"], p["wall"]
    Rb = R * p["taper"]
    prof = [(0.0, 0.0), (Rb, 0.0), (R, H), (R - t, H), (Rb - t, t * 1.5), (0.0, t * 1.5)]
    body = lathe(prof)
    hh = H * p["handle_height"]
    yc = H / 2 + rng.uniform(-0.05, 0.05) * H
    a = np.linspace(-math.pi / 2, math.pi / 2, 24)
    # a C-shaped handle in the xy plane, its ends sunk into the wall at +x
    x_wall = (Rb + (R - Rb) * ((yc + hh / 2 * np.sin(a)) / H)) - t * 0.5
    path = np.stack([x_wall + p["handle_reach"] * np.cos(a), yc + hh / 2 * np.sin(a), 0 * a], 1)
    return [body, tube(path, p["handle_thickness"])], [0, 1], p


def classic_laptop(rng: np.random.Generator) -> Built:
    """A slab base with a keyboard block and a slab lid opened 70–130°."""
    p = {
        "width": rng.uniform(0.25, 0.40),
        "depth_ratio": rng.uniform(0.62, 0.75),
        "base_thickness": rng.uniform(0.012, 0.022),
        "screen_thickness": rng.uniform(0.005, 0.009),
        "opening_deg": rng.uniform(70.0, 130.0),
    }
    w, d = p["width"], p["width"] * p["depth_ratio"]
    tb, ts = p["base_thickness"], p["screen_thickness"]
    base = box((w, tb, d), (0, tb / 2, 0))
    keys = box((w * 0.82, 0.002, d * 0.45), (0, tb + 0.001, d * 0.05))  # keyboard block
    # screen: a slab hinged at the back top edge (z = -d/2), rotated back from closed
    alpha = math.radians(p["opening_deg"])
    screen = box((w, ts, d), (0, ts / 2, d / 2))  # closed: lying on +z from the hinge
    rot = rot_x(-alpha)  # about the hinge axis (x): closed (α=0) points +z, 90° points +y
    screen = transform(screen, rot, (0, tb, -d / 2))
    return [base, keys, screen], [0, 0, 0], p


def classic_camera(rng: np.random.Generator) -> Built:
    """A box body with a lens barrel along +z, an optional grip and viewfinder, a shutter and a dial."""
    p = {
        "width": rng.uniform(0.09, 0.15),
        "height_ratio": rng.uniform(0.55, 0.75),
        "depth_ratio": rng.uniform(0.35, 0.55),
        "lens_radius_ratio": rng.uniform(0.22, 0.34),
        "lens_length_ratio": rng.uniform(0.25, 0.9),
        "grip": float(rng.uniform() < 0.8),
        "viewfinder": float(rng.uniform() < 0.6),
    }
    w = p["width"]
    h, d = w * p["height_ratio"], w * p["depth_ratio"]
    rl = min(w * p["lens_radius_ratio"], h * 0.45)
    ll = w * p["lens_length_ratio"]
    parts = [box((w, h, d))]
    lens_x = -0.08 * w if p["grip"] else 0.0
    lens = lathe([(0, 0), (rl, 0), (rl, ll * 0.7), (rl * 1.08, ll * 0.75), (rl * 1.08, ll),
                  (rl * 0.8, ll), (rl * 0.8, ll * 0.97), (0, ll * 0.97)], 32)
    parts.append(transform(lens, Y_TO_Z, (lens_x, -0.05 * h, d / 2 - 0.002)))
    if p["grip"]:
        parts.append(box((w * 0.2, h * 0.92, d * 0.45), (w * 0.38, -0.02 * h, d / 2 + d * 0.2)))
    # shutter button and mode dial on top
    parts.append(transform(cylinder(w * 0.05, h * 0.08, 16), None, (w * 0.32, h / 2 + h * 0.03, d * 0.1)))
    parts.append(transform(cylinder(w * 0.08, h * 0.06, 24), None, (-w * 0.3, h / 2 + h * 0.02, -d * 0.05)))
    if p["viewfinder"]:
        parts.append(box((w * 0.28, h * 0.22, d * 0.8), (lens_x, h / 2 + h * 0.1, -d * 0.05)))
    return parts, [0] * len(parts), p
