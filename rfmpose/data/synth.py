"""The synthetic NOCS world: procedural objects on tables, rendered into the REAL275/SPD layout.

``generate_world`` writes::

    root/world.json                      generator parameters, seed, shapes
    root/obj_models/<model>.npz          vertices, triangles, part_ids of every shape (metres)
    root/{train,test}/scene_k/NNNN_{depth,mask,color}.png, NNNN_meta.txt, NNNN_label.json
    root/seq/scene_k/...                 tracking sequences: a smooth camera path, static scene
    root/test_seen/scene_k/...           optional: new scenes of the train shapes

Train scenes use train shapes only and test/sequence scenes test shapes only (disjoint
instances). The optional ``test_seen`` split renders new scenes and views of the *train*
shapes: evaluated against ``test``, it separates how well a model generalises to new views
from how well it generalises to new shapes. Everything is a function of the seed; the world is generated in a temporary folder
next to ``root`` and renamed at the end, so an interrupted run leaves no half world.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.categories import CATEGORIES, HANDLE_CATEGORY
from rfmpose.data.meshes import Mesh, make_shape_set
from rfmpose.data.readers import label_json
from rfmpose.data.shapes import check_selection
from rfmpose.data.user_meshes import load_user_meshes
from rfmpose.data.camera import REAL_INTRINSICS
from rfmpose.data.render import (
    CATEGORY_COLORS, Scene, SceneObject, distractor_mesh, hemisphere_eye, look_at,
    place_on_table, render, sample_camera, table_geometry,
)
from rfmpose.errors import UserError
from rfmpose.fileio import remove_stale_staging, staging_folder

WORLD_VERSION = 1
SPLIT_KEYS = {"train": 0, "test": 1, "seq": 2, "test_seen": 3}
#: ``data.world.mesh_splits`` → the shape splits the user's meshes join.
MESH_SPLITS = {"both": ("train", "test"), "train": ("train",), "test": ("test",)}


def _range(x: Any) -> tuple[float, float]:
    if isinstance(x, (int, float)):
        return float(x), float(x)
    lo, hi = x
    return float(lo), float(hi)


def build_scene(
    rng: np.random.Generator,
    shapes: dict[str, Mesh],
    objects_per_scene: tuple[int, int] = (4, 6),
    distractors: tuple[int, int] = (1, 2),
    radius: float = 0.28,
) -> Scene:
    """A table with ``objects_per_scene`` shapes (categories as distinct as possible) and
    distractor boxes/cylinders."""
    by_cat: dict[str, list[str]] = {c: [] for c in CATEGORIES}
    for name, m in shapes.items():
        by_cat[m.category].append(name)
    present = [c for c in CATEGORIES if by_cat[c]]  # all six, unless a world of the user's meshes
    lo, hi = objects_per_scene
    n = int(rng.integers(lo, hi + 1))
    cats = list(rng.permutation(len(present))[: min(n, len(present))])
    cats += list(rng.integers(0, len(present), max(0, n - len(present))))
    chosen = [shapes[by_cat[present[c]][rng.integers(len(by_cat[present[c]]))]] for c in cats]
    nd = int(rng.integers(distractors[0], distractors[1] + 1))
    extra = [distractor_mesh(rng) for _ in range(nd)]
    placed = place_on_table(chosen + extra, rng, radius)
    objects, background = [], table_geometry(rng)
    inst = 0
    for mesh, R, t in placed:
        if mesh.category:
            inst += 1
            base = np.array(CATEGORY_COLORS[mesh.category])
            color = tuple(np.clip(base + rng.normal(0, 0.08, 3), 0, 1))
            objects.append(SceneObject(mesh, R, t, inst, color))
        else:
            background.append(SceneObject(mesh, R, t, 0, tuple(rng.uniform(0.2, 0.9, 3))))
    return Scene(objects, background)


def frame_label(scene: Scene, R_cw: np.ndarray, t_cw: np.ndarray, mask: np.ndarray,
                handle_pixels: dict[int, int]) -> dict[str, Any]:
    """The label dict (SPD's ``_label.pkl`` keys, written as ``_label.json``) of the instances
    visible in ``mask``."""
    keep = [o for o in scene.objects if (mask == o.inst_id).any()]
    lab: dict[str, list] = {k: [] for k in ("class_ids", "instance_ids", "model_list", "size",
                                            "scales", "rotations", "translations", "poses",
                                            "handle_visibility", "bboxes")}
    for o in keep:
        R = R_cw @ o.R
        t = R_cw @ o.t + t_cw
        s = o.mesh.scale
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = s * R, t
        ys, xs = np.nonzero(mask == o.inst_id)
        npix = len(ys)
        handle = 1
        if o.mesh.category == HANDLE_CATEGORY:
            handle = int(handle_pixels.get(o.inst_id, 0) >= max(10, 0.02 * npix))
        lab["class_ids"].append(CATEGORIES.index(o.mesh.category) + 1)
        lab["instance_ids"].append(o.inst_id)
        lab["model_list"].append(o.mesh.name)
        lab["size"].append(o.mesh.nocs_size)
        lab["scales"].append(s)
        lab["rotations"].append(R)
        lab["translations"].append(t)
        lab["poses"].append(pose)
        lab["handle_visibility"].append(handle)
        lab["bboxes"].append([ys.min(), xs.min(), ys.max() + 1, xs.max() + 1])  # y1 x1 y2 x2
    out: dict[str, Any] = {
        "class_ids": lab["class_ids"], "instance_ids": lab["instance_ids"],
        "model_list": lab["model_list"],
        "size": np.asarray(lab["size"], np.float32).reshape(-1, 3),
        "scales": np.asarray(lab["scales"], np.float32),
        "rotations": np.asarray(lab["rotations"], np.float32).reshape(-1, 3, 3),
        "translations": np.asarray(lab["translations"], np.float32).reshape(-1, 3),
        "poses": np.asarray(lab["poses"], np.float32).reshape(-1, 4, 4),
        "handle_visibility": lab["handle_visibility"],
        "bboxes": np.asarray(lab["bboxes"], np.int32).reshape(-1, 4),
    }
    return out


def write_frame(folder: Path, index: int, scene: Scene, R_cw, t_cw, rng, color: bool,
                noise: bool = True) -> int:
    """Render and write one frame; returns the number of labelled instances."""
    from PIL import Image

    r = render(scene, R_cw, t_cw, REAL_INTRINSICS, rng, noise=noise, color=color)
    stem = folder / f"{index:04d}"
    Image.fromarray(r.depth).save(f"{stem}_depth.png", compress_level=1)
    Image.fromarray(r.mask).save(f"{stem}_mask.png", compress_level=6)
    if color and r.color is not None:
        Image.fromarray(r.color).save(f"{stem}_color.png", compress_level=1)
    label = frame_label(scene, R_cw, t_cw, r.mask, r.handle_pixels)
    with open(f"{stem}_meta.txt", "w") as f:
        for o in scene.objects:
            f.write(f"{o.inst_id} {CATEGORIES.index(o.mesh.category) + 1} {o.mesh.name}\n")
    Path(f"{stem}_label.json").write_text(label_json(label), encoding="utf-8")
    return len(label["instance_ids"])


def sequence_cameras(rng: np.random.Generator, frames: int, distance=(0.5, 1.0),
                     elevation_deg=(30.0, 65.0)) -> list[tuple[np.ndarray, np.ndarray]]:
    """A smooth camera path: an arc of 120–220° around the table with gently varying height and
    distance (at most ~2° of azimuth between frames for 100+ frames)."""
    a0 = rng.uniform(0, 360)
    sweep = rng.uniform(120, 220) * rng.choice([-1, 1])
    d0, e0 = rng.uniform(*distance), rng.uniform(*elevation_deg)
    target = np.array([rng.normal(0, 0.03), 0.0, rng.normal(0, 0.03)])
    phase = rng.uniform(0, 2 * math.pi)
    out = []
    for i in range(frames):
        s = i / max(frames - 1, 1)
        eye = hemisphere_eye(
            d0 + 0.08 * math.sin(2 * math.pi * s + phase),
            e0 + 8.0 * math.sin(math.pi * s + phase),
            a0 + sweep * s,
            target,
        )
        out.append(look_at(eye, target))
    return out


def _target_folder(root: str | Path, overwrite: bool) -> Path:
    """``root`` as a path; an existing folder is refused unless ``overwrite``."""
    root = Path(root)
    if root.exists() and not overwrite:
        raise UserError(f"world folder {root} exists; remove it or pass overwrite=true "
                        "(data.world.overwrite=true on the command line)")
    return root


def _world_params(train_scenes, test_scenes, seq_count, seq_frames, objects_per_scene, seed,
                  frames_per_scene, test_frames_per_scene, train_shapes, test_shapes, distractors,
                  color, noise, seen_test_scenes, families="classic", meshes=None, mesh_units="m",
                  mesh_splits="both") -> dict[str, Any]:
    """The checked generator parameters, as ``world.json`` records them."""
    for name, val in (("train_scenes", train_scenes), ("test_scenes", test_scenes),
                      ("seq_count", seq_count), ("train_shapes", train_shapes),
                      ("test_shapes", test_shapes), ("seen_test_scenes", seen_test_scenes)):
        if int(val) < 0:
            raise UserError(f"world parameter {name}={val}; expected a non-negative integer")
    opr = tuple(int(x) for x in _range(objects_per_scene))
    dr = tuple(int(x) for x in _range(distractors))
    if opr[0] < 1 or opr[1] < opr[0]:
        raise UserError(f"objects_per_scene={objects_per_scene}; expected n ≥ 1 or [lo, hi]")
    params = dict(train_scenes=int(train_scenes), test_scenes=int(test_scenes),
                  seq_count=int(seq_count), seq_frames=int(seq_frames), objects_per_scene=list(opr),
                  seed=int(seed), frames_per_scene=int(frames_per_scene),
                  test_frames_per_scene=int(test_frames_per_scene), train_shapes=int(train_shapes),
                  test_shapes=int(test_shapes), distractors=list(dr), color=bool(color),
                  noise=bool(noise))
    if seen_test_scenes:  # only then, so that worlds without the split keep their world.json
        params["seen_test_scenes"] = int(seen_test_scenes)
    if check_selection(str(families)) != "classic":  # likewise: classic worlds keep theirs
        params["families"] = str(families)
    if meshes:
        if mesh_splits not in MESH_SPLITS:
            raise UserError(f"data.world.mesh_splits={mesh_splits!r}; expected one of {', '.join(MESH_SPLITS)}")
        params.update(meshes=str(meshes), mesh_units=str(mesh_units), mesh_splits=str(mesh_splits))
    elif families == "none":
        raise UserError("data.world.families=none draws no procedural shapes; give your own with "
                        "data.world.meshes=DIR, or choose classic, train, heldout or all")
    return params


def _world_shapes(params: dict[str, Any]) -> dict[str, dict[str, Mesh]]:
    """The shapes of each split: the procedural families' and the user's meshes; a one-line
    error when a split that renders scenes would have none."""
    families = params.get("families", "classic")
    shapes = {"train": {}, "test": {}}
    if families != "none":
        shapes = {"train": make_shape_set(params["seed"], "train", params["train_shapes"], families),
                  "test": make_shape_set(params["seed"], "test", params["test_shapes"], families)}
    if params.get("meshes"):
        splits = MESH_SPLITS[params["mesh_splits"]]
        for split, user in load_user_meshes(params["meshes"], params["mesh_units"], splits).items():
            shapes[split].update(user)
    needs = {"train": params["train_scenes"] or params.get("seen_test_scenes", 0),
             "test": params["test_scenes"] or params["seq_count"]}
    for split, needed in needs.items():
        if needed and not shapes[split]:
            raise UserError(f"world has no {split} shapes for the {split} scenes it renders; raise "
                            f"data.world.{split}_shapes or add your meshes to that split (data.world.mesh_splits)")
    return shapes


def _world_jobs(train_scenes, test_scenes, seq_count, seq_frames, frames_per_scene,
                test_frames_per_scene, seen_test_scenes) -> list[tuple[str, int, int]]:
    """``(split, scene index, frames)`` of every scene folder, in generation order."""
    jobs: list[tuple[str, int, int]] = []
    jobs += [("train", k, frames_per_scene) for k in range(1, train_scenes + 1)]
    jobs += [("test", k, test_frames_per_scene) for k in range(1, test_scenes + 1)]
    jobs += [("seq", k, seq_frames) for k in range(1, seq_count + 1)]
    jobs += [("test_seen", k, test_frames_per_scene) for k in range(1, int(seen_test_scenes) + 1)]
    return jobs


def _partial_folder(root: Path) -> Path:
    """A fresh, empty folder next to ``root`` to generate the world in (after removing what
    killed generations left there)."""
    root.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(root)
    tmp = staging_folder(root, "partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    return tmp


def _write_models(folder: Path, shapes: dict[str, dict[str, Mesh]]) -> None:
    folder.mkdir()
    for split_shapes in shapes.values():
        for name, m in split_shapes.items():
            np.savez(folder / f"{name}.npz", vertices=m.vertices.astype(np.float32),
                     triangles=m.triangles, part_ids=m.part_ids)


def _render_scenes(tmp: Path, jobs: list[tuple[str, int, int]], shapes: dict[str, dict[str, Mesh]],
                   params: dict[str, Any], seed: int, color: bool, noise: bool, bar) -> dict[str, int]:
    """Render every job's scene folder under ``tmp``; labelled instances per split."""
    opr, dr = tuple(params["objects_per_scene"]), tuple(params["distractors"])
    counts = {"train": 0, "test": 0, "seq": 0, **({"test_seen": 0} if "seen_test_scenes" in params else {})}
    for split, k, nframes in jobs:
        rng = np.random.default_rng([seed, SPLIT_KEYS[split], k])
        pool = shapes["train" if split in ("train", "test_seen") else "test"]
        scene = build_scene(rng, pool, opr, dr)
        folder = tmp / split / f"scene_{k}"
        folder.mkdir(parents=True)
        cams = (sequence_cameras(rng, nframes) if split == "seq"
                else [sample_camera(rng) for _ in range(nframes)])
        for i, (R_cw, t_cw) in enumerate(cams):
            counts[split] += write_frame(folder, i, scene, R_cw, t_cw, rng, color, noise)
            bar.update(1)
    return counts


def _world_info(params: dict[str, Any], jobs: list[tuple[str, int, int]], counts: dict[str, int],
                shapes: dict[str, dict[str, Mesh]]) -> dict[str, Any]:
    """The ``world.json`` record."""
    return {
        "version": WORLD_VERSION, "generator": "rfmpose.data.synth.generate_world",
        "params": params, "intrinsics": REAL_INTRINSICS.__dict__,
        "frames": {s: sum(j[2] for j in jobs if j[0] == s) for s in SPLIT_KEYS if s in counts},
        "labelled_instances": counts,
        "shapes": {name: {"category": m.category, "split": split, "scale": m.scale,
                          "nocs_size": m.nocs_size.tolist(), "params": m.params, "family": m.family}
                   for split, ss in shapes.items() for name, m in ss.items()},
    }


def _replace_world(root: Path, tmp: Path) -> None:
    """Move the finished world ``tmp`` to ``root``, replacing what is there."""
    if root.exists():
        trash = staging_folder(root, "old")
        os.replace(root, trash)
        os.replace(tmp, root)
        shutil.rmtree(trash)
    else:
        os.replace(tmp, root)


def _fill_world(tmp: Path, root: Path, jobs, shapes, params, seed, color, noise, progress) -> None:
    """Write models, scenes and ``world.json`` into ``tmp``, then move it to ``root``."""
    _write_models(tmp / "obj_models", shapes)
    from rfmpose.progress import progress as progress_counter

    total = sum(j[2] for j in jobs)
    if progress:
        print(f"[rfmpose.data] rendering the synthetic world into {root}: {total} frames "
              f"(a few minutes on 2 CPU cores; later runs reuse it)", file=sys.stderr, flush=True)
    bar = progress_counter(total, f"rendering {root.name}", "frame", progress)
    counts = _render_scenes(tmp, jobs, shapes, params, seed, color, noise, bar)
    bar.close()
    info = _world_info(params, jobs, counts, shapes)
    (tmp / "world.json").write_text(json.dumps(info, indent=1, sort_keys=True))
    _replace_world(root, tmp)


def _print_speed(root: Path, total: int, dt: float) -> None:
    print(f"[rfmpose.data] wrote {root}: {total} frames in {dt:.1f} s "
          f"({total / max(dt, 1e-9):.1f} frames/s)", file=sys.stderr)


def generate_world(
    root: str | Path,
    train_scenes: int = 150,
    test_scenes: int = 50,
    seq_count: int = 2,
    seq_frames: int = 120,
    objects_per_scene: int | tuple[int, int] = (4, 6),
    seed: int = 0,
    frames_per_scene: int = 4,
    test_frames_per_scene: int = 2,
    train_shapes: int = 20,
    test_shapes: int = 6,
    distractors: int | tuple[int, int] = (1, 2),
    color: bool = False,
    noise: bool = True,
    seen_test_scenes: int = 0,
    families: str = "classic",
    meshes: str | Path | None = None,
    mesh_units: str = "m",
    mesh_splits: str = "both",
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Generate a synthetic world under ``root`` (see the module docstring) and return ``root``.

    Args:
        root: Target folder; must not exist unless ``overwrite``.
        train_scenes: Scene folders in the train split.
        test_scenes: Scene folders in the test split.
        seq_count: Tracking sequences.
        seq_frames: Frames per tracking sequence.
        objects_per_scene: Objects per scene, a number or an inclusive ``(lo, hi)`` range.
        seed: Everything is a function of it.
        frames_per_scene: Views rendered per train scene.
        test_frames_per_scene: Views rendered per test scene.
        train_shapes: Shape instances per category in the train split.
        test_shapes: Shape instances per category in the test split.
        distractors: Distractor boxes/cylinders per scene (number or range).
        color: Also write a shaded ``_color.png``.
        noise: Apply the depth sensor model.
        seen_test_scenes: Scene folders in the ``test_seen`` split (new scenes of the train
            shapes, ``test_frames_per_scene`` views each; 0: no such split).
        families: The shape families both splits draw (:mod:`rfmpose.data.shapes`).
        meshes: A folder of the user's own meshes (:mod:`rfmpose.data.user_meshes`).
        mesh_units: Their unit: ``m``, ``cm`` or ``mm``.
        mesh_splits: The splits they join: ``both``, ``train`` or ``test``.
        overwrite: Replace an existing world.
        progress: Report progress (a bar on a terminal, one-line reports otherwise).
    """
    root = _target_folder(root, overwrite)
    params = _world_params(train_scenes, test_scenes, seq_count, seq_frames, objects_per_scene, seed,
                           frames_per_scene, test_frames_per_scene, train_shapes, test_shapes,
                           distractors, color, noise, seen_test_scenes, families, meshes, mesh_units,
                           mesh_splits)
    jobs = _world_jobs(train_scenes, test_scenes, seq_count, seq_frames, frames_per_scene,
                       test_frames_per_scene, seen_test_scenes)
    _write_world(root, jobs, _world_shapes(params), params, progress)
    return root


def _write_world(root: Path, jobs, shapes, params: dict[str, Any], progress: bool) -> None:
    """Fill a partial folder next to ``root``, then move it there: no half world on a failure."""
    tmp = _partial_folder(root)
    t0 = time.perf_counter()
    try:
        _fill_world(tmp, root, jobs, shapes, params, params["seed"], params["color"], params["noise"], progress)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if progress:
        _print_speed(root, sum(j[2] for j in jobs), time.perf_counter() - t0)


def missing_world(root: str | Path) -> UserError:
    """The one-line error of a synthetic ``data.root`` without ``world.json``."""
    return UserError(f"no synthetic world at {root} ({Path(root) / 'world.json'} not found); build one "
                     f"with `rfmpose data synth data.root={root}` or point data.root at an existing world")


def load_world_info(root: str | Path) -> dict[str, Any]:
    """``world.json`` of a generated world, of the version this code reads.

    Raises:
        UserError: No ``world.json`` (:func:`missing_world`), one that is not JSON or not UTF-8,
            or whose ``version`` is missing, not an integer or not :data:`WORLD_VERSION`.
    """
    path = Path(root) / "world.json"
    if not path.exists():
        raise missing_world(root)
    try:
        info = json.loads(path.read_bytes())
    except (OSError, ValueError) as exc:  # ValueError: bad JSON or not UTF-8
        raise UserError(f"corrupt {path}: {type(exc).__name__}: {' '.join(str(exc).split())}") from None
    version = info.get("version") if isinstance(info, dict) else None
    if type(version) is not int or version != WORLD_VERSION:
        got = f"version {version!r}" if isinstance(info, dict) and "version" in info else "no version"
        raise UserError(f"{path} has {got}; expected version {WORLD_VERSION}, the synthetic world "
                        f"version this rfmpose reads (regenerate the world: `rfmpose data synth "
                        f"data.root={root} data.world.overwrite=true`)")
    return info


def load_model(root: str | Path, name: str) -> Mesh:
    """A world's shape ``name`` from ``obj_models/`` (category from ``world.json``)."""
    path = Path(root) / "obj_models" / f"{name}.npz"
    if not path.exists():
        raise UserError(f"missing model file {path}")
    cat = name.split("_")[0]
    with np.load(path, allow_pickle=False) as z:
        return Mesh(z["vertices"].astype(np.float64), z["triangles"], z["part_ids"], cat, name)
