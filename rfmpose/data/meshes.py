"""Procedural meshes of the six NOCS categories, in NOCS canonical frames and real-world sizes.

Every mesh is built in metres from a handful of shape parameters drawn from a seeded RNG, then
translated so that the centre of its axis-aligned bounding box is the origin. Frames follow
NOCS: +y is up (and the symmetry axis of bottle, bowl, can and mug), a mug's handle points
along +x, a laptop's hinge runs along x at the back (−z) with the keyboard facing +y and the
screen rising behind it, and a camera's lens barrel points along +z.

A mesh is a :class:`Mesh` of numpy ``vertices (V, 3)`` float64 and ``triangles (F, 3)`` int32;
``part_ids (F,)`` tag the parts (for the mug, part 1 is the handle, used for its visibility).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from rfmpose.categories import CATEGORIES

#: Triangles per full revolution of surfaces of revolution.
SEGMENTS = 48

#: Sizes stated in the data issue (metres): what each generator's parameters stay within.
SIZE_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "bottle": {"height": (0.15, 0.30)},
    "bowl": {"width": (0.12, 0.20)},
    "can": {"width": (0.06, 0.075), "height": (0.10, 0.15)},
    "mug": {"width": (0.07, 0.10)},  # body diameter, handle excluded
    "laptop": {"width": (0.25, 0.40)},
    "camera": {"width": (0.09, 0.15)},
}


@dataclass
class Mesh:
    """A triangle mesh in its canonical object frame (metres).

    Attributes:
        vertices: ``(V, 3)`` float64.
        triangles: ``(F, 3)`` int32, indices into ``vertices``.
        part_ids: ``(F,)`` int32 part label per triangle (0 = main body; mug handle = 1).
        category: NOCS category name.
        name: Model name (unique within a world).
        params: The shape parameters it was built from.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    part_ids: np.ndarray
    category: str
    name: str = ""
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def extent(self) -> np.ndarray:
        """Side lengths of the axis-aligned bounding box (metres)."""
        return self.vertices.max(0) - self.vertices.min(0)

    @property
    def scale(self) -> float:
        """NOCS scale: the bounding-box diagonal in metres."""
        return float(np.linalg.norm(self.extent))

    @property
    def nocs_size(self) -> np.ndarray:
        """Bounding-box side lengths normalised to a unit diagonal (the label's ``size``)."""
        return self.extent / self.scale

    def to_open3d(self):  # pragma: no cover - convenience
        """An ``open3d.geometry.TriangleMesh`` copy."""
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices), o3d.utility.Vector3iVector(self.triangles)
        )
        mesh.compute_vertex_normals()
        return mesh


# -- primitives -------------------------------------------------------------------------------
Part = tuple[np.ndarray, np.ndarray]


def lathe(profile: list[tuple[float, float]], segments: int = SEGMENTS) -> Part:
    """Surface of revolution about +y of a profile of ``(radius, y)`` points.

    A point with radius 0 becomes a single pole vertex; the profile should start and end on the
    axis for a closed surface.
    """
    theta = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    cos, sin = np.cos(theta), np.sin(theta)
    verts: list[np.ndarray] = []
    rings: list[np.ndarray] = []  # vertex indices of each profile point
    n = 0
    for r, y in profile:
        if r <= 1e-9:
            verts.append(np.array([[0.0, y, 0.0]]))
            rings.append(np.array([n]))
            n += 1
        else:
            verts.append(np.stack([r * cos, np.full(segments, y), r * sin], 1))
            rings.append(np.arange(n, n + segments))
            n += segments
    tris: list[np.ndarray] = []
    nxt = np.roll(np.arange(segments), -1)
    for a, b in zip(rings[:-1], rings[1:]):
        if len(a) == 1 and len(b) == 1:
            continue
        if len(a) == 1:
            tris.append(np.stack([np.full(segments, a[0]), b[nxt], b], 1))
        elif len(b) == 1:
            tris.append(np.stack([a, a[nxt], np.full(segments, b[0])], 1))
        else:
            tris.append(np.stack([a, a[nxt], b[nxt]], 1))
            tris.append(np.stack([a, b[nxt], b], 1))
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32)


def box(size: tuple[float, float, float], center=(0.0, 0.0, 0.0)) -> Part:
    """An axis-aligned box of side lengths ``size`` centred at ``center``."""
    sx, sy, sz = (s / 2 for s in size)
    v = np.array(
        [[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)], dtype=float
    ) + np.asarray(center, float)
    f = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        dtype=np.int32,
    )
    return v, f


def cylinder(radius: float, height: float, segments: int = 32) -> Part:
    """A closed cylinder about +y, centred at the origin."""
    h = height / 2
    return lathe([(0, -h), (radius, -h), (radius, h), (0, h)], segments)


def tube(path: np.ndarray, radius: float, segments: int = 16) -> Part:
    """A closed tube of circular cross-section swept along a polyline ``(P, 3)``."""
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0])
    theta = np.linspace(0, 2 * math.pi, segments, endpoint=False)
    verts = []
    for p, t in zip(path, tangents):
        u = np.cross(t, ref)
        if np.linalg.norm(u) < 1e-6:
            u = np.cross(t, [1.0, 0, 0])
        u /= np.linalg.norm(u)
        w = np.cross(t, u)
        verts.append(p + radius * (np.outer(np.cos(theta), u) + np.outer(np.sin(theta), w)))
    v = np.concatenate(verts + [path[:1], path[-1:]])
    nxt = np.roll(np.arange(segments), -1)
    tris = []
    for i in range(len(path) - 1):
        a, b = i * segments + np.arange(segments), (i + 1) * segments + np.arange(segments)
        tris += [np.stack([a, b[nxt], a[nxt]], 1), np.stack([a, b, b[nxt]], 1)]
    start, end = len(v) - 2, len(v) - 1
    first, last = np.arange(segments), (len(path) - 1) * segments + np.arange(segments)
    tris += [np.stack([np.full(segments, start), first[nxt], first], 1)]
    tris += [np.stack([np.full(segments, end), last, last[nxt]], 1)]
    return v, np.concatenate(tris).astype(np.int32)


def transform(part: Part, rot: np.ndarray | None = None, trans=(0.0, 0.0, 0.0)) -> Part:
    """``part`` rotated by ``rot`` then translated by ``trans``."""
    v, f = part
    if rot is not None:
        v = v @ np.asarray(rot).T
    return v + np.asarray(trans, float), f


def rot_x(angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about x."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def merge(parts: list[Part], part_ids: list[int] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate parts into one vertex/triangle list, with a part id per triangle."""
    part_ids = part_ids or [0] * len(parts)
    verts, tris, ids, n = [], [], [], 0
    for (v, f), pid in zip(parts, part_ids):
        verts.append(v)
        tris.append(f + n)
        ids.append(np.full(len(f), pid, np.int32))
        n += len(v)
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32), np.concatenate(ids)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    return x * x * (3 - 2 * x)


# -- categories -------------------------------------------------------------------------------
def _bottle(rng: np.random.Generator) -> tuple[list[Part], list[int], dict]:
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
        prof.append((r + (rn - r) * _smoothstep(s), hb + s * hs))
    y_neck_top = h - hc
    prof += [(rn, y_neck_top), (rn * 1.12, y_neck_top), (rn * 1.12, h), (0.0, h)]
    return [lathe(prof)], [0], p


def _bowl(rng: np.random.Generator) -> tuple[list[Part], list[int], dict]:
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


def _can(rng: np.random.Generator) -> tuple[list[Part], list[int], dict]:
    p = {"width": rng.uniform(0.06, 0.075), "height": rng.uniform(0.10, 0.15),
         "neck": rng.uniform(0.004, 0.008), "lid_recess": rng.uniform(0.002, 0.005)}
    r, h, n = p["width"] / 2, p["height"], p["neck"]
    prof = [(0.0, 0.002), (r * 0.85, 0.0), (r, 0.006), (r, h - 2 * n), (r - n, h - 0.3 * n),
            (r - n, h), (r - 1.6 * n, h), (r - 1.6 * n, h - p["lid_recess"]), (0.0, h - p["lid_recess"])]
    return [lathe(prof)], [0], p


def _mug(rng: np.random.Generator) -> tuple[list[Part], list[int], dict]:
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


def _laptop(rng: np.random.Generator) -> tuple[list[Part], list[int], dict]:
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


def _camera(rng: np.random.Generator) -> tuple[list[Part], list[int], dict]:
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
    to_z = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # +y → +z
    lens_x = -0.08 * w if p["grip"] else 0.0
    lens = lathe([(0, 0), (rl, 0), (rl, ll * 0.7), (rl * 1.08, ll * 0.75), (rl * 1.08, ll),
                  (rl * 0.8, ll), (rl * 0.8, ll * 0.97), (0, ll * 0.97)], 32)
    parts.append(transform(lens, to_z, (lens_x, -0.05 * h, d / 2 - 0.002)))
    if p["grip"]:
        parts.append(box((w * 0.2, h * 0.92, d * 0.45), (w * 0.38, -0.02 * h, d / 2 + d * 0.2)))
    # shutter button and mode dial on top
    parts.append(transform(cylinder(w * 0.05, h * 0.08, 16), None, (w * 0.32, h / 2 + h * 0.03, d * 0.1)))
    parts.append(transform(cylinder(w * 0.08, h * 0.06, 24), None, (-w * 0.3, h / 2 + h * 0.02, -d * 0.05)))
    if p["viewfinder"]:
        parts.append(box((w * 0.28, h * 0.22, d * 0.8), (lens_x, h / 2 + h * 0.1, -d * 0.05)))
    return parts, [0] * len(parts), p


GENERATORS: dict[str, Callable[[np.random.Generator], tuple[list[Part], list[int], dict]]] = {
    "bottle": _bottle, "bowl": _bowl, "camera": _camera,
    "can": _can, "laptop": _laptop, "mug": _mug,
}


def make_mesh(category: str, rng: np.random.Generator | int, name: str = "") -> Mesh:
    """One random shape instance of ``category``, centred on its bounding box.

    Args:
        category: One of :data:`rfmpose.categories.CATEGORIES`.
        rng: A numpy Generator or an int seed.
        name: Model name to record.
    """
    if category not in GENERATORS:
        raise ValueError(f"unknown category {category!r}; expected one of {', '.join(CATEGORIES)}")
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    parts, ids, params = GENERATORS[category](rng)
    v, f, pid = merge(parts, ids)
    v = v - (v.max(0) + v.min(0)) / 2
    params = {k: float(x) for k, x in params.items()}
    return Mesh(v, f, pid, category, name or category, params)


def model_name(category: str, split: str, index: int) -> str:
    """The model name of shape ``index`` of ``category`` in ``split`` (``train``/``test``)."""
    return f"{category}_{split}_{index:03d}"


def make_shape_set(seed: int, split: str, count: int) -> dict[str, Mesh]:
    """``count`` shapes per category for ``split``, keyed by model name.

    Train and test shapes come from separate RNG streams, so the sets are disjoint.
    """
    split_key = {"train": 0, "test": 1}[split]
    out: dict[str, Mesh] = {}
    for ci, cat in enumerate(CATEGORIES):
        for i in range(count):
            rng = np.random.default_rng([seed, 7919, split_key, ci, i])
            name = model_name(cat, split, i)
            out[name] = make_mesh(cat, rng, name)
    return out
