"""The user's own meshes as world shapes: ``data.world.meshes=DIR``.

``DIR`` holds one folder per NOCS category, named as the category (``DIR/mug/*.obj``,
``DIR/camera/*.ply``, ...), with meshes in any format Open3D reads (``.obj``, ``.ply``, ``.stl``,
``.off``, ``.gltf``, ``.glb``; other files, such as ``.mtl`` materials and textures, are
skipped). Each mesh must be in the NOCS canonical frame of its category (docs/data.md): +y up,
a mug's handle along +x, a camera's lens along +z, a laptop's hinge along x at the back (−z);
it is re-centred on its bounding box and scaled from ``units`` to metres. A mug's handle (its
part 1, which the renderer counts for the handle's visibility) is the triangles beyond the
body's radius on +x.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from rfmpose.categories import CATEGORIES, HANDLE_CATEGORY
from rfmpose.data.meshes import Mesh
from rfmpose.errors import UserError

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".gltf", ".glb")
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}

#: The largest extent a shape of any category may have (metres), after the unit conversion.
EXTENT_RANGE = (0.02, 1.0)


def mesh_files(root: str | Path) -> dict[str, list[Path]]:
    """The mesh files under ``root``, by category (sorted); a one-line error for a missing
    folder, a folder that is not a category's, or no mesh at all."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"data.world.meshes={root}: no such folder; expected a folder with one "
                        f"subfolder per category ({', '.join(CATEGORIES)})")
    files: dict[str, list[Path]] = {}
    for sub in sorted(p for p in root.iterdir() if not p.name.startswith(".")):
        if not sub.is_dir():
            continue
        if sub.name not in CATEGORIES:
            raise UserError(f"{sub}: not a category folder; expected folders named {', '.join(CATEGORIES)}")
        found = sorted(p for p in sub.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
        if found:
            files[sub.name] = found
    if not files:
        raise UserError(f"data.world.meshes={root}: no mesh files ({', '.join(MESH_SUFFIXES)}) in "
                        f"any category folder ({', '.join(CATEGORIES)})")
    return files


def read_mesh(path: Path, category: str, units: str, name: str) -> Mesh:
    """One mesh file as a world shape (metres, centred on its bounding box).

    Raises:
        UserError: Naming the file: unreadable or empty, degenerate (no area, or flat along an
            axis), of an implausible size for ``units``, or a mug without a handle on +x.
    """
    import open3d as o3d

    if units not in UNITS:
        raise UserError(f"data.world.mesh_units={units!r}; expected one of {', '.join(UNITS)}")
    mesh = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(mesh.vertices, np.float64) * UNITS[units]
    f = np.asarray(mesh.triangles, np.int64)
    if len(v) < 3 or len(f) < 1 or not np.isfinite(v).all():
        raise UserError(f"{path}: no triangles read (an empty, unreadable or point-only mesh); "
                        "expected a triangle mesh")
    f = f[(f >= 0).all(1) & (f < len(v)).all(1)]
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    f = f[area > 0]
    if len(f) < 4:
        raise UserError(f"{path}: fewer than 4 triangles of non-zero area; it would not render")
    used = np.unique(f)
    v = v - (v[used].max(0) + v[used].min(0)) / 2
    extent = v[used].max(0) - v[used].min(0)
    lo, hi = EXTENT_RANGE
    if not lo <= extent.max() <= hi:
        raise UserError(f"{path}: largest extent {extent.max():.4g} m with mesh_units={units}; expected "
                        f"{lo}–{hi} m (declare the file's unit with data.world.mesh_units=m|cm|mm)")
    if extent.min() < 5e-4:
        raise UserError(f"{path}: flat ({1000 * extent.min():.2g} mm thick along an axis); it would not render")
    part_ids = np.zeros(len(f), np.int32)
    if category == HANDLE_CATEGORY:
        part_ids = _mug_handle(path, v, f)
    return Mesh(v, f.astype(np.int32), part_ids, category, name, {}, "user")


def _mug_handle(path: Path, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Part ids of a mug: 1 for the triangles beyond the body's radius on +x (the handle)."""
    radius = (v[:, 2].max() - v[:, 2].min()) / 2  # the body is round; its z extent is its diameter
    axis_x = float(np.median(v[np.abs(v[:, 2]) > 0.8 * radius, 0]))  # where the body is widest in z
    beyond = v[f].mean(1)[:, 0] > axis_x + radius + 0.002
    if axis_x > -0.002 or not beyond.any():
        raise UserError(f"{path}: a mug with nothing beyond its body on +x; expected the NOCS mug "
                        "frame (y up, the handle along +x)")
    return beyond.astype(np.int32)


def load_user_meshes(root: str | Path, units: str, splits: tuple[str, ...]) -> dict[str, dict[str, Mesh]]:
    """Every mesh under ``root`` as a world shape of each of ``splits``: split → model name
    (``<category>_<split>_user<NNN>``, in sorted file order) → mesh."""
    out: dict[str, dict[str, Mesh]] = {split: {} for split in splits}
    for category, paths in mesh_files(root).items():
        for k, path in enumerate(paths):
            mesh = read_mesh(path, category, units, category)
            mesh.params = {"source": str(path.relative_to(root))}
            for split in splits:
                name = f"{category}_{split}_user{k:03d}"
                out[split][name] = replace(mesh, name=name)
    return out
