"""Camera families beyond ``classic``: DSLR, mirrorless, compact, action and instant cameras.

NOCS frame: y up, the lens pointing along +z, the body's long side along x. A camera is chiral:
held from behind (looking along +z) the user's right hand is on −x, so the grip and the shutter
of real cameras are on −x and the lens mount is offset towards +x. These families follow real
cameras; the ``classic`` family is their mirror image (its grip on +x), so a world of both
teaches that the grip's side is no cue to trust. Widths (x extent, metres) are drawn from each
family's own range.
"""

from __future__ import annotations

import numpy as np

from rfmpose.data.primitives import Part, Y_TO_Z, box, cylinder, extrude, lathe, rounded_box, transform

Built = tuple[list[Part], list[int], dict]


def _lens(radius: float, length: float, ring: float, hood: bool) -> Part:
    """A lens barrel lathed about +y (rotate with ``Y_TO_Z``): mount, focus ring, front rim."""
    r, L = radius, max(length, 0.004)
    prof = [(0.0, 0.0), (r * 0.95, 0.0), (r * 0.95, L * 0.25), (r * ring, L * 0.3), (r * ring, L * 0.6),
            (r, L * 0.65), (r, L)]
    if hood:
        prof += [(r * 1.15, L * 1.0), (r * 1.2, L * 1.25), (r * 1.05, L * 1.25), (r * 0.85, L)]
    prof += [(r * 0.75, L * 0.98), (0.0, L * 0.98)]
    return lathe(prof, 32)


def _hump(width: float, height: float, depth: float, x: float, y0: float, z: float) -> Part:
    """A prism hump (a trapezoid in the xy plane) standing on ``y0``, centred on ``x``, ``z``."""
    trapezoid = np.array([[-width / 2, 0.0], [width / 2, 0.0], [width * 0.3, height], [-width * 0.3, height]])
    v, f = extrude(trapezoid, -depth / 2, depth / 2)
    return v + np.array([x, y0, z]), f


def _mirror_x(parts: list[Part]) -> list[Part]:
    """``parts`` mirrored through the yz plane (x → −x), triangles turned to keep their sides."""
    return [(v * np.array([-1.0, 1.0, 1.0]), f[:, ::-1].copy()) for v, f in parts]


def _top_controls(rng: np.random.Generator, w: float, h: float, d: float, x_shutter: float) -> list[Part]:
    """A shutter button and a mode dial on the top plate (at y = h / 2)."""
    parts = [transform(cylinder(w * 0.035, h * 0.07, 16), None, (x_shutter, h / 2 + h * 0.03, d * 0.15))]
    if rng.uniform() < 0.8:
        parts.append(transform(cylinder(w * rng.uniform(0.05, 0.08), h * 0.07, 24), None,
                               (-w * rng.uniform(0.25, 0.35), h / 2 + h * 0.03, -d * 0.05)))
    return parts


def dslr_camera(rng: np.random.Generator) -> Built:
    """A DSLR: a deep body, a tall grip on −x, a prism hump over an off-centre lens mount and a
    lens of any length from a pancake to a short telephoto, with an optional hood."""
    p = {
        "width": rng.uniform(0.12, 0.16),
        "height_ratio": rng.uniform(0.66, 0.8),
        "depth_ratio": rng.uniform(0.42, 0.58),
        "grip_width": rng.uniform(0.2, 0.3),
        "grip_reach": rng.uniform(0.25, 0.45),
        "hump_height": rng.uniform(0.14, 0.24),
        "lens_offset_x": rng.uniform(0.03, 0.12),
        "lens_radius_ratio": rng.uniform(0.24, 0.36),
        "lens_length_ratio": rng.uniform(0.25, 1.3),
        "hood": float(rng.uniform() < 0.3),
    }
    w = p["width"]
    h, d = w * p["height_ratio"], w * p["depth_ratio"]
    rl = min(w * p["lens_radius_ratio"], 0.45 * h)
    lx = -p["lens_offset_x"] * w
    gw = w * p["grip_width"]
    parts = [rounded_box((w, h, d), 0.1 * h)]
    reach = d * p["grip_reach"]  # how far the grip stands out in front of the body
    parts.append(rounded_box((gw, h * 0.94, 0.9 * d + reach), 0.35 * gw,
                             (w / 2 - gw / 2, -0.03 * h, 0.05 * d + reach / 2)))
    parts.append(_hump(w * 0.34, h * p["hump_height"], d * 0.75, lx, h / 2 - 0.002, -d * 0.05))
    lens = _lens(rl, w * p["lens_length_ratio"], rng.uniform(1.02, 1.1), bool(p["hood"]))
    parts.append(transform(lens, Y_TO_Z, (lx, -0.04 * h, d / 2 - 0.002)))
    parts += _top_controls(rng, w, h, d, w / 2 - gw / 2)
    return _mirror_x(parts), [0] * len(parts), p  # built grip on +x, then turned to real handedness


def mirrorless_camera(rng: np.random.Generator) -> Built:
    """A mirrorless body: thin, a small grip, a small centred finder hump or a flat top with a
    corner finder, and a short lens."""
    p = {
        "width": rng.uniform(0.11, 0.14),
        "height_ratio": rng.uniform(0.55, 0.7),
        "depth_ratio": rng.uniform(0.26, 0.36),
        "grip_reach": rng.uniform(0.2, 0.6),
        "hump": float(rng.uniform() < 0.6),
        "lens_offset_x": rng.uniform(0.0, 0.1),
        "lens_radius_ratio": rng.uniform(0.2, 0.3),
        "lens_length_ratio": rng.uniform(0.12, 0.7),
    }
    w = p["width"]
    h, d = w * p["height_ratio"], w * p["depth_ratio"]
    rl = min(w * p["lens_radius_ratio"], 0.45 * h)
    lx = -p["lens_offset_x"] * w
    gw = w * 0.2
    parts = [rounded_box((w, h, d), 0.08 * h)]
    parts.append(rounded_box((gw, h * 0.9, d * (1 + p["grip_reach"])), 0.3 * gw,
                             (w / 2 - gw / 2, -0.04 * h, d * p["grip_reach"] / 2)))
    if p["hump"]:
        parts.append(_hump(w * 0.26, h * 0.16, d * 0.8, lx, h / 2 - 0.002, -d * 0.05))
    else:
        parts.append(box((w * 0.22, h * 0.06, d * 0.6), (-w * 0.34, h / 2 + h * 0.03, -d * 0.15)))
    lens = _lens(rl, w * p["lens_length_ratio"], rng.uniform(1.0, 1.08), False)
    parts.append(transform(lens, Y_TO_Z, (lx, -0.03 * h, d / 2 - 0.002)))
    parts += _top_controls(rng, w, h, d, w / 2 - gw / 2)
    return _mirror_x(parts), [0] * len(parts), p  # built grip on +x, then turned to real handedness


def compact_camera(rng: np.random.Generator) -> Built:
    """A compact: nearly a rounded box, with a small lens ring (retracted or nearly flush) off
    centre, a flash window and a shutter button."""
    p = {
        "width": rng.uniform(0.09, 0.12),
        "height_ratio": rng.uniform(0.55, 0.66),
        "depth_ratio": rng.uniform(0.2, 0.36),
        "lens_offset_x": rng.uniform(-0.15, 0.15),
        "lens_radius_ratio": rng.uniform(0.14, 0.26),
        "lens_length_ratio": rng.uniform(0.015, 0.18),
    }
    w = p["width"]
    h, d = w * p["height_ratio"], w * p["depth_ratio"]
    rl = min(w * p["lens_radius_ratio"], 0.42 * h)
    lx = p["lens_offset_x"] * w
    parts = [rounded_box((w, h, d), rng.uniform(0.1, 0.3) * h)]
    ring = lathe([(0.0, 0.0), (rl * 1.2, 0.0), (rl * 1.2, w * 0.006), (rl, w * 0.008),
                  (rl, w * p["lens_length_ratio"]), (rl * 0.7, w * p["lens_length_ratio"]),
                  (0.0, w * p["lens_length_ratio"] * 0.9)], 32)
    parts.append(transform(ring, Y_TO_Z, (lx, -0.04 * h, d / 2 - 0.001)))
    flash_x = -np.sign(lx or -1.0) * w * 0.33
    parts.append(box((w * 0.16, h * 0.1, 0.003), (flash_x, h * 0.32, d / 2)))
    parts.append(transform(cylinder(w * 0.04, h * 0.06, 16), None, (-w * 0.3, h / 2 + h * 0.02, 0.0)))
    return parts, [0] * len(parts), p


def action_camera(rng: np.random.Generator) -> Built:
    """An action camera: a small rounded block with a square lens housing in a front corner."""
    p = {
        "width": rng.uniform(0.055, 0.075),
        "height_ratio": rng.uniform(0.66, 0.8),
        "depth_ratio": rng.uniform(0.42, 0.62),
        "housing_ratio": rng.uniform(0.36, 0.5),
        "housing_reach": rng.uniform(0.15, 0.3),
    }
    w = p["width"]
    h, d = w * p["height_ratio"], w * p["depth_ratio"]
    s, reach = w * p["housing_ratio"], w * p["housing_reach"]
    cx, cy = -(w / 2 - s / 2 - 0.06 * w), h / 2 - s / 2 - 0.06 * h
    parts = [rounded_box((w, h, d), 0.12 * h)]
    parts.append(rounded_box((s, s, reach), 0.15 * s, (cx, cy, d / 2 + reach / 2 - 0.001)))
    parts.append(transform(cylinder(s * 0.32, reach * 0.6, 24), Y_TO_Z, (cx, cy, d / 2 + reach)))
    parts.append(transform(cylinder(w * 0.07, h * 0.05, 16), None, (w * 0.25, h / 2 + h * 0.02, 0.0)))
    return parts, [0] * len(parts), p


def instant_camera(rng: np.random.Generator) -> Built:
    """An instant camera (calibration-only style): a deep block, a large lens barrel low
    and centred, a flash window and a viewfinder on the top corners."""
    p = {
        "width": rng.uniform(0.1, 0.15),
        "height_ratio": rng.uniform(0.68, 0.85),
        "depth_ratio": rng.uniform(0.6, 0.85),
        "lens_radius_ratio": rng.uniform(0.22, 0.3),
        "lens_length_ratio": rng.uniform(0.12, 0.3),
        "lens_height": rng.uniform(-0.2, 0.0),
    }
    w = p["width"]
    h, d = w * p["height_ratio"], w * p["depth_ratio"]
    rl = min(w * p["lens_radius_ratio"], 0.4 * h)
    parts = [rounded_box((w, h, d), rng.uniform(0.05, 0.15) * h)]
    lens = _lens(rl, w * p["lens_length_ratio"], rng.uniform(1.0, 1.06), False)
    parts.append(transform(lens, Y_TO_Z, (0.0, p["lens_height"] * h, d / 2 - 0.002)))
    parts.append(box((w * 0.26, h * 0.12, 0.004), (w * 0.28, h * 0.36, d / 2)))  # flash window
    parts.append(box((w * 0.14, h * 0.1, d * 0.3), (-w * 0.32, h / 2 + h * 0.05 - 0.002, d * 0.2)))  # finder
    return parts, [0] * len(parts), p
