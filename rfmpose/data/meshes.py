"""Procedural meshes of the six NOCS categories, in NOCS canonical frames and real-world sizes.

Every mesh is built in metres from a handful of shape parameters drawn from a seeded RNG, then
translated so that the centre of its axis-aligned bounding box is the origin. Frames follow
NOCS: +y is up (and the symmetry axis of bottle, bowl, can and mug), a mug's handle points
along +x, a laptop's hinge runs along x at the back (−z) with the keyboard facing +y and the
screen rising behind it, and a camera's lens barrel points along +z.

A mesh is a :class:`Mesh` of numpy ``vertices (V, 3)`` float64 and ``triangles (F, 3)`` int32;
``part_ids (F,)`` tag the parts (for the mug, part 1 is the handle, used for its visibility).
The generators are grouped into shape families (:mod:`rfmpose.data.shapes`); the building
blocks are in :mod:`rfmpose.data.primitives`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rfmpose.categories import CATEGORIES
from rfmpose.data.primitives import merge
from rfmpose.data.shapes import FAMILIES, family_names

#: Sizes of the ``classic`` family (metres): what its generators' parameters stay within.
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
        family: The shape family it was drawn from (:mod:`rfmpose.data.shapes`).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    part_ids: np.ndarray
    category: str
    name: str = ""
    params: dict[str, Any] = field(default_factory=dict)
    family: str = "classic"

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


def make_mesh(category: str, rng: np.random.Generator | int, name: str = "", family: str = "classic") -> Mesh:
    """One random shape instance of ``category``, centred on its bounding box.

    Args:
        category: One of :data:`rfmpose.categories.CATEGORIES`.
        rng: A numpy Generator or an int seed.
        name: Model name to record.
        family: A family of ``category`` in :data:`rfmpose.data.shapes.FAMILIES`.
    """
    if category not in FAMILIES:
        raise ValueError(f"unknown category {category!r}; expected one of {', '.join(CATEGORIES)}")
    if family not in FAMILIES[category]:
        raise ValueError(f"unknown {category} family {family!r}; expected one of {', '.join(FAMILIES[category])}")
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    parts, ids, params = FAMILIES[category][family].build(rng)
    v, f, pid = merge(parts, ids)
    v = v - (v.max(0) + v.min(0)) / 2
    params = {k: float(x) for k, x in params.items()}
    return Mesh(v, f, pid, category, name or category, params, family)


def model_name(category: str, split: str, index: int) -> str:
    """The model name of shape ``index`` of ``category`` in ``split`` (``train``/``test``)."""
    return f"{category}_{split}_{index:03d}"


def make_shape_set(seed: int, split: str, count: int, families: str = "classic") -> dict[str, Mesh]:
    """``count`` shapes per category for ``split``, keyed by model name.

    Train and test shapes come from separate RNG streams, so the sets are disjoint. Shape ``i``
    of a category is drawn from the ``i mod n``-th of the ``n`` families that ``families``
    selects (:func:`rfmpose.data.shapes.family_names`), so every family is equally present;
    ``classic`` draws exactly the shapes of worlds made before families existed.
    """
    split_key = {"train": 0, "test": 1}[split]
    out: dict[str, Mesh] = {}
    for ci, cat in enumerate(CATEGORIES):
        names = family_names(cat, families)
        for i in range(count):
            rng = np.random.default_rng([seed, 7919, split_key, ci, i])
            name = model_name(cat, split, i)
            out[name] = make_mesh(cat, rng, name, names[i % len(names)])
    return out
