"""Mesh building blocks: surfaces of revolution, boxes, prisms, tubes, transforms.

A part is a ``(vertices (V, 3), triangles (F, 3))`` pair in metres; :func:`merge` joins parts
into one mesh with a part id per triangle. Parts may overlap: the renderer casts rays, so
meshes need not be watertight unions.
"""

from __future__ import annotations

import math

import numpy as np

#: Triangles per full revolution of surfaces of revolution.
SEGMENTS = 48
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


def smoothstep(x):
    """``3x² − 2x³``: a smooth ramp from 0 to 1 on ``[0, 1]``."""
    return x * x * (3 - 2 * x)


def rot_y(angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about y."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


#: Maps a part built along +y onto +z (a lens barrel lathed about y, pointing forwards).
Y_TO_Z = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)


def rounded_rect(width: float, height: float, radius: float, corner_segments: int = 5) -> np.ndarray:
    """A convex rounded rectangle ``(P, 2)`` centred at the origin, counter-clockwise."""
    r = min(radius, 0.499 * width, 0.499 * height)
    cx, cy = width / 2 - r, height / 2 - r
    pts = []
    for k, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
        a = np.linspace(k * math.pi / 2, (k + 1) * math.pi / 2, corner_segments)
        pts.append(np.stack([sx * cx + r * np.cos(a), sy * cy + r * np.sin(a)], 1))
    return np.concatenate(pts)


def extrude(polygon: np.ndarray, z0: float, z1: float) -> Part:
    """A closed prism: the convex ``polygon (P, 2)`` in the xy plane swept from ``z0`` to ``z1``."""
    p = len(polygon)
    lo = np.column_stack([polygon, np.full(p, z0)])
    hi = np.column_stack([polygon, np.full(p, z1)])
    v = np.concatenate([lo, hi, [[*polygon.mean(0), z0], [*polygon.mean(0), z1]]])
    i, j = np.arange(p), np.roll(np.arange(p), -1)
    c0, c1 = 2 * p, 2 * p + 1
    tris = [np.stack([i, j, j + p], 1), np.stack([i, j + p, i + p], 1),
            np.stack([np.full(p, c0), j, i], 1), np.stack([np.full(p, c1), i + p, j + p], 1)]
    return v, np.concatenate(tris).astype(np.int32)


def rounded_box(size: tuple[float, float, float], radius: float, center=(0.0, 0.0, 0.0)) -> Part:
    """A box of side lengths ``size`` whose four edges along z are rounded by ``radius``."""
    v, f = extrude(rounded_rect(size[0], size[1], radius), -size[2] / 2, size[2] / 2)
    return v + np.asarray(center, float), f


def scale(part: Part, factors) -> Part:
    """``part`` scaled per axis about the origin."""
    v, f = part
    return v * np.asarray(factors, float), f
