"""``rfmpose predict``: poses of point clouds read from files, written as JSON.

Inputs (``cfg.predict.*``, set by the CLI flags):

- ``--input F.npz`` holding ``points`` ``(M, N, 3)`` and ``category`` ``(M,)`` strings (or
  ``--category NAME`` for all of them when the file has no ``category``);
- ``--input F.npy`` (``(N, 3)``, or ``(M, N, 3)``) or ``--input F.ply`` with ``--category NAME``;
- ``--depth D.png --mask M.png --intrinsics fx,fy,cx,cy|FILE --category NAME [--instance ID]``:
  the cloud is the back-projection of the mask ∧ depth > 0 pixels (depth in millimetres; with a
  BOP ``scene_camera.json`` as FILE, the camera and depth scale of the depth file's image id). A
  binary mask (values in {0, 1} or {0, 255}) selects its non-zero pixels; an instance mask
  (NOCS style, 255 = background) selects ``--instance ID``, which may be left out when the mask
  holds one instance only.

Output (``--output F.json``, written atomically): a list with one entry per object in input
order, ``{"index", "category", "R" (3×3), "t" (3)}`` plus ``"size"`` when the model predicts
one. With ``--candidates``, also ``OUT.candidates.npz`` next to it: every object's K candidates,
their scores and what the ranker kept (:mod:`rfmpose.viewer.candidates`), for ``rfmpose view OUT.json``;
the two are one transaction (:func:`rfmpose.fileio.write_files`): both are replaced, or neither.
Every bad input raises :class:`rfmpose.errors.UserError` before the output is touched; an
output that is one of the input files, or read-only, is refused before any work.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.data.camera import parse_intrinsics
from rfmpose.errors import UserError

POINT_SUFFIXES = (".npz", ".npy", ".ply")
#: Below this share of points kept by the cloud filter, predict notes the object on stderr.
LOW_INLIER_FRACTION = 0.9


def _get(cfg: Any, key: str, default: Any = None) -> Any:
    section = cfg.get("predict") if hasattr(cfg, "get") else None
    value = section.get(key) if section is not None and hasattr(section, "get") else None
    return default if value is None else value


def _load_npz(path: Path, category: str | None) -> tuple[list[np.ndarray], list[Any]]:
    import zipfile

    if not zipfile.is_zipfile(path):  # else np.load takes it for a pickle and says so
        raise UserError(f"--input {path}: cannot read the .npz (not a zip archive of arrays); expected points "
                        f"(M, N, 3) and category (M,) saved with numpy.savez")
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = set(data.files)
            if "points" not in keys:
                raise UserError(f"--input {path}: no 'points' array (found: {', '.join(sorted(keys)) or 'none'}); "
                                f"expected points (M, N, 3) and category (M,)")
            points = np.asarray(data["points"])
            cats = np.asarray(data["category"]) if "category" in keys else None
    except UserError:
        raise
    except Exception as exc:  # zipfile, pickle refusal, truncated file, ...
        raise UserError(f"--input {path}: cannot read the .npz ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if points.ndim == 2:
        points = points[None]
    if points.ndim != 3:
        raise UserError(f"--input {path}: points has shape {tuple(points.shape)}; expected (M, N, 3)")
    if len(points) == 0:
        raise UserError(f"--input {path}: points has shape {tuple(points.shape)}: no clouds; expected (M, N, 3) "
                        f"with M >= 1")
    if cats is None:
        if category is None:
            raise UserError(f"--input {path}: no 'category' array; add one (M strings) or pass --category NAME")
        names: list[Any] = [category] * len(points)
    else:
        if category is not None:
            raise UserError(f"--input {path} holds a 'category' array; drop --category")
        if cats.dtype.kind not in "US":
            raise UserError(f"--input {path}: category has dtype {cats.dtype}; expected M strings")
        names = [c.decode("utf-8", "replace") if isinstance(c, bytes) else str(c)
                 for c in np.atleast_1d(cats).reshape(-1).tolist()]
        if len(names) != len(points):
            raise UserError(f"--input {path}: {len(points)} clouds but {len(names)} categories")
    return list(points), names


def _load_npy(path: Path) -> list[np.ndarray]:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise UserError(f"--input {path}: cannot read the .npy ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(arr, np.ndarray):
        raise UserError(f"--input {path}: not a single array; use .npz for several arrays")
    if arr.ndim == 3:
        return list(arr)
    return [arr]


def _read_ply_reporting(path: Path) -> tuple[Any, str]:
    """Open3D's cloud of ``path`` and what its reader reported: Open3D warns on Python's stdout,
    RPly on the C stderr, and a failed read still returns a cloud (of unreliable points)."""
    import contextlib
    import io
    import tempfile

    import open3d as o3d

    log = io.StringIO()
    with tempfile.TemporaryFile() as err:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(err.fileno(), 2)
        try:
            with contextlib.redirect_stdout(log), \
                    o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Warning):
                cloud = o3d.io.read_point_cloud(str(path), format="ply", remove_nan_points=False,
                                                remove_infinite_points=False)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        err.seek(0)
        rply = err.read().decode("utf-8", "replace")
    return cloud, log.getvalue() + "\n" + rply


def _ply_vertex_properties(path: Path) -> list[str]:
    """Property names of the vertex element in the header of a .ply that Open3D has read."""
    names: list[str] = []
    in_vertex = False
    with open(path, "rb") as f:
        for raw in f:
            parts = raw.decode("ascii", "replace").split()
            if parts[:1] == ["end_header"]:
                break
            if parts[:1] == ["element"]:
                in_vertex = parts[1:2] == ["vertex"]
            elif parts[:1] == ["property"] and in_vertex:
                names.append(parts[-1])
    return names


def _load_ply(path: Path) -> list[np.ndarray]:
    """The points of an ASCII or binary .ply read by Open3D, ``(N, 3)`` float64."""
    def fail(why: str) -> UserError:
        return UserError(f"--input {path}: {why}")

    cloud, report = _read_ply_reporting(path)
    report = re.sub(r"\x1b\[[0-9;]*m", "", report)
    if "Read PLY failed" in report or "RPly:" in report:
        lines = [ln.strip() for ln in report.splitlines() if ln.strip()]
        detail = "; ".join(ln.replace("[Open3D WARNING] ", "") for ln in lines)
        detail = "".join(c if c.isprintable() else "?" for c in detail)[:300]
        if "unable to open file" in report:
            raise fail(f"cannot open the .ply ({detail}); expected a readable file")
        if "number of vertex <= 0" in report:
            raise fail(f"the .ply holds no points ({detail}); expected vertices with x, y, z")
        if "unable to parse header" in report:
            raise fail(f"not a .ply file ({detail}); expected a 'ply' ... 'end_header' header")
        raise fail(f"the .ply is truncated or corrupt ({detail}); expected every vertex its header declares")
    props = _ply_vertex_properties(path)
    if not {"x", "y", "z"} <= set(props):  # Open3D fills a missing coordinate with zeros
        raise fail(f"the .ply vertices have properties {', '.join(props) or 'none'}; expected x, y, z")
    points = np.array(cloud.points, dtype=np.float64)
    if len(points) == 0:
        raise fail("the .ply holds no points; expected vertices with x, y, z")
    return [points]


def depth_and_camera(cfg: Any) -> tuple[np.ndarray, Any]:
    """The ``--depth`` image in millimetres and its camera: ``--intrinsics``, or for a BOP
    ``scene_camera.json`` the entry of the image id in the depth file's name (``depth/000012.png``:
    image 12), its ``cam_K``, with its ``depth_scale`` applied to the depth.

    Raises:
        UserError: Bad intrinsics or depth image; a depth file not named by an image id, or an id
            that the scene_camera.json does not list.
    """
    from rfmpose.data.bop import SCENE_CAMERA, image_camera
    from rfmpose.data.readers import read_depth

    depth_path, intr_path = Path(str(_get(cfg, "depth"))).expanduser(), Path(str(_get(cfg, "intrinsics"))).expanduser()
    if intr_path.name != SCENE_CAMERA:
        intr = parse_intrinsics(str(_get(cfg, "intrinsics")))
        return read_depth(depth_path, strict=True), intr
    if not depth_path.stem.isdigit():
        raise UserError(f"--depth {depth_path}: with --intrinsics {intr_path} (BOP) the depth file must be named "
                        f"by its image id, as depth/000012.png")
    depth = read_depth(depth_path, strict=True)
    intr, depth_scale = image_camera(intr_path, int(depth_path.stem), depth.shape)
    return depth * depth_scale, intr


def _load_depth_mask(cfg: Any) -> np.ndarray:
    from rfmpose.data.camera import backproject
    from rfmpose.data.readers import read_mask

    depth_path, mask_path = _get(cfg, "depth"), _get(cfg, "mask")
    intr_text = _get(cfg, "intrinsics")
    missing = [flag for flag, v in (("--depth", depth_path), ("--mask", mask_path),
                                    ("--intrinsics", intr_text)) if v is None]
    if missing:
        raise UserError(f"a depth input needs --depth, --mask and --intrinsics; missing {', '.join(missing)}")
    depth, intr = depth_and_camera(cfg)
    mask = read_mask(Path(str(mask_path)).expanduser())
    if depth.shape != mask.shape:
        raise UserError(f"--depth {depth_path} is {depth.shape[1]}x{depth.shape[0]} but --mask {mask_path} "
                        f"is {mask.shape[1]}x{mask.shape[0]}; they must match")
    values = set(np.unique(mask).tolist())
    binary = values <= {0, 1} or values <= {0, 255}
    instance = _get(cfg, "instance")
    if instance is not None:
        try:
            inst = int(str(instance))
        except ValueError:
            raise UserError(f"--instance {instance!r}: expected an integer instance id") from None
        if inst not in values:
            raise UserError(f"--instance {inst} does not occur in --mask {mask_path} "
                            f"(values: {_listing(sorted(values))})")
        if inst == 255 and not binary:
            raise UserError(f"--instance 255 is the background of the instance mask {mask_path}; choose one of "
                            f"{_listing(sorted(values - {255}))}")
        select = mask == inst
    elif values == {255}:
        raise UserError(f"--mask {mask_path} holds no instance: every pixel is 255 (background)")
    elif values == {0}:
        raise UserError(f"--mask {mask_path} selects no pixels: every pixel is 0")
    elif binary:
        select = mask > 0
    else:
        ids = sorted(values - {255})
        if len(ids) != 1:
            raise UserError(f"--mask {mask_path} holds instances {_listing(ids)} (255 = background); "
                            f"choose one with --instance ID")
        select = mask == ids[0]
    points = backproject(depth, select, intr)
    if len(points) == 0:
        raise UserError(f"--mask {mask_path}: the selected pixels have no valid depth (> 0) in {depth_path}")
    from rfmpose.api import MAX_DISTANCE_M

    median = float(np.median(points[:, 2]))
    if median > MAX_DISTANCE_M:
        raise UserError(f"--depth {depth_path}: the masked pixels are {median:.3g} m away (median); expected an "
                        f"object within {MAX_DISTANCE_M:g} m: the depth PNG must hold millimetres (uint16)")
    return points


def _listing(values: list[int], most: int = 12) -> str:
    """``1, 2, 3`` or, for long lists, ``0, 1, ..., 254 (255 values)``."""
    if len(values) <= most:
        return ", ".join(str(v) for v in values)
    return f"{', '.join(str(v) for v in values[: most - 1])}, ..., {values[-1]} ({len(values)} values)"


def load_inputs(cfg: Any) -> tuple[list[np.ndarray], list[Any]]:
    """Clouds and categories named by ``cfg.predict`` (not yet validated).

    Raises:
        UserError: Missing or conflicting flags, or an unreadable file.
    """
    input_path, depth = _get(cfg, "input"), _get(cfg, "depth")
    category = _get(cfg, "category")
    category = None if category is None else str(category)
    if input_path is not None and depth is not None:
        raise UserError("give either --input FILE or --depth/--mask/--intrinsics, not both")
    if input_path is None and depth is None and _get(cfg, "mask") is None:
        raise UserError("no input: give --input FILE (.npz/.npy/.ply) or --depth D.png --mask M.png "
                        "--intrinsics fx,fy,cx,cy --category NAME")
    if input_path is None:
        if category is None:
            raise UserError("a depth input needs --category NAME")
        return [_load_depth_mask(cfg)], [category]
    path = Path(str(input_path)).expanduser()
    if not path.is_file():
        raise UserError(f"--input {path} does not exist or is not a file")
    suffix = path.suffix.lower()
    if suffix not in POINT_SUFFIXES:
        raise UserError(f"--input {path}: unsupported file type {suffix or '(none)'}; expected "
                        f"{', '.join(POINT_SUFFIXES)}")
    if suffix == ".npz":
        return _load_npz(path, category)
    clouds = _load_npy(path) if suffix == ".npy" else _load_ply(path)
    if category is None:
        raise UserError(f"--input {path}: a {suffix} cloud needs --category NAME")
    return clouds, [category] * len(clouds)


def _as_list(value: Any) -> Any:
    return np.asarray(value, dtype=float).round(8).tolist()


def records(poses: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The JSON entries of :meth:`rfmpose.api.PoseEstimator.estimate_batch` results."""
    out = []
    for p in poses:
        rec = {"index": int(p["index"]), "category": p["category"], "R": _as_list(p["R"]), "t": _as_list(p["t"])}
        if "size" in p:
            rec["size"] = _as_list(p["size"])
        if "inlier_fraction" in p:
            rec["inlier_fraction"] = round(float(p["inlier_fraction"]), 4)
        if "confidence" in p:
            rec["confidence"] = round(float(p["confidence"]), 4)
        out.append(rec)
    return out


#: BOP19's results columns (bop.felk.cvut.cz, "Format of results").
BOP_COLUMNS = "scene_id,im_id,obj_id,score,R,t,time"


def bop_obj_ids(value: Any) -> dict[str, int]:
    """``category -> obj_id`` of ``--bop-obj-ids`` (``mug=12,bowl=3``); the NOCS class ids
    (bottle 1, bowl 2, camera 3, can 4, laptop 5, mug 6) for the categories it does not name.

    Raises:
        UserError: A pair that is not ``category=positive integer``, or an unknown category.
    """
    from rfmpose.categories import CATEGORIES

    ids = {name: i + 1 for i, name in enumerate(CATEGORIES)}
    for pair in [p for p in str(value or "").split(",") if p.strip()]:
        name, _, number = pair.partition("=")
        name = name.strip()
        if name not in ids or not number.strip().isdigit() or int(number) < 1:
            raise UserError(f"--bop-obj-ids {value}: {pair!r} is not category=id with a category of "
                            f"{', '.join(CATEGORIES)} and a positive integer id")
        ids[name] = int(number)
    return ids


def bop_csv(poses: list[dict[str, Any]], scene: int, image: int, obj_ids: dict[str, int], seconds: float) -> str:
    """The BOP19 results CSV of one image's estimates: ``R`` as 9 numbers (row-major, model →
    camera), ``t`` in millimetres, ``time`` the seconds the image took. The score is the
    estimate's confidence (a calibrated model), else 1."""
    lines = [BOP_COLUMNS]
    for p in poses:
        R = " ".join(f"{v:.6f}" for v in np.asarray(p["R"], np.float64).reshape(-1))
        t = " ".join(f"{1000.0 * v:.3f}" for v in np.asarray(p["t"], np.float64).reshape(-1))
        score = f"{float(p['confidence']):.4f}" if "confidence" in p else "1"
        lines.append(f"{int(scene)},{int(image)},{obj_ids[p['category']]},{score},{R},{t},{seconds:.4f}")
    return "\n".join(lines) + "\n"


def check_output(cfg: Any) -> Path:
    """The ``--output`` path, refused before any work if it cannot or must not be written.

    Raises:
        UserError: No ``--output``, a folder, an input file (``--input``, ``--depth``,
            ``--mask``, ``--intrinsics``, ``--ckpt``), a read-only file, a symlink or a device,
            or an unwritable folder; the same for the ``--candidates`` file next to it.
    """
    from rfmpose.fileio import check_writable

    output = _get(cfg, "output")
    if output is None:
        raise UserError("no --output FILE.json given")
    output = Path(str(output)).expanduser()
    if output.is_dir():
        raise UserError(f"--output {output} is a folder; expected a .json file path")
    from rfmpose.viewer.candidates import candidates_path_of_output

    targets = [("--output", output)]
    if _get(cfg, "candidates", False):  # both outputs are checked before the first is written
        targets.append(("--candidates", candidates_path_of_output(output)))
    for name, target in targets:
        for flag in ("input", "depth", "mask", "intrinsics", "ckpt"):
            value = _get(cfg, flag, cfg.get("ckpt") if flag == "ckpt" else None)
            try:  # the same file also through a symlink, a hard link or another spelling of the path
                same = value is not None and os.path.samefile(target, Path(str(value)).expanduser())
            except OSError:  # either does not exist (or --ckpt is not a path)
                same = False
            if same:
                raise UserError(f"{name} {target} is the same file as --{flag} {value}; choose another output "
                                f"path (writing it would overwrite the input)")
    fmt = str(_get(cfg, "format", "json") or "json")
    suffix = {"json": ".json", "bop": ".csv"}.get(fmt)
    if suffix is None:
        raise UserError(f"--format {fmt}: expected json or bop")
    if output.suffix.lower() != suffix:
        what = "JSON" if fmt == "json" else "the BOP19 CSV (--format bop)"
        raise UserError(f"--output {output}: predict writes {what}; expected a path ending in {suffix}"
                        + (" (or --format bop for a .csv)" if fmt == "json" and output.suffix.lower() == ".csv" else ""))
    if fmt == "bop" and _get(cfg, "candidates", False):
        raise UserError("--candidates goes with the JSON output (rfmpose view reads it), not with --format bop")
    if fmt == "bop":
        bop_obj_ids(_get(cfg, "bop_obj_ids"))  # a bad mapping is refused before any work
    existing = output.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent  # the output's folders are created when it is written
    if not existing.is_dir() or not os.access(existing, os.W_OK):
        raise UserError(f"--output {output}: cannot create it under {existing} (not a writable folder)")
    for name, target in targets:
        try:
            check_writable(target)
        except UserError as exc:
            raise UserError(f"{name} {exc}") from None
    return output


def run(cfg: Any) -> int:
    """Estimate poses for ``cfg.predict`` and write them to ``cfg.predict.output``.

    Raises:
        UserError: Bad flags, input, category or checkpoint; nothing is written then.
    """
    from rfmpose.api import PoseEstimator, validate_inputs
    from rfmpose.config import int_setting
    from rfmpose.fileio import json_safe
    from rfmpose.inference.loading import BASELINE_PREFIX
    from rfmpose.inference.settings import from_config

    output = check_output(cfg)
    clouds, categories = load_inputs(cfg)
    clouds, categories = validate_inputs(clouds, categories)
    ckpt = _get(cfg, "ckpt", cfg.get("ckpt"))
    if str(ckpt or "").startswith(BASELINE_PREFIX):
        raise UserError(f"--ckpt {ckpt}: predict needs a model (a checkpoint or a model name such as "
                        "bundled); baselines score a test split: rfmpose eval ckpt=baseline:centroid")
    settings = from_config(cfg)  # the one reading of eval, predict and track
    seed = int_setting("seed", cfg.get("seed", 0) or 0, minimum=0)
    estimator = PoseEstimator.from_checkpoint(ckpt, settings, device=str(_get(cfg, "device", "cpu")), seed=seed)
    with_candidates = bool(_get(cfg, "candidates", False))
    obj_ids = bop_obj_ids(_get(cfg, "bop_obj_ids")) if _get(cfg, "format") == "bop" else None
    start = time.perf_counter()
    poses = estimator.estimate_batch(clouds, categories, return_candidates=with_candidates)
    seconds = time.perf_counter() - start
    outputs = candidate_file(cfg, estimator, clouds, poses, output) if with_candidates else {}
    saved = next(iter(outputs), None)
    if obj_ids is not None:
        outputs[output] = bop_csv(poses, int(_get(cfg, "bop_scene", 0) or 0), int(_get(cfg, "bop_image", 0) or 0),
                                  obj_ids, seconds)
    else:
        outputs[output] = json.dumps(json_safe(records(poses)), indent=2, allow_nan=False) + "\n"
    write_outputs(outputs, output)
    print(f"rfmpose predict: {len(poses)} pose(s) -> {output}")
    for p in poses:
        if p.get("inlier_fraction", 1.0) < LOW_INLIER_FRACTION:
            print(f"note: object {p['index']}: the cloud filter kept {100 * p['inlier_fraction']:.0f} % of its points "
                  "(the rest lie far from the object: check its mask; inlier_fraction in the output)", file=sys.stderr)
    if saved is not None:
        print(f"candidates: {saved} (see them: rfmpose view {output})")
    return 0


def write_outputs(outputs: dict[Path, str | bytes], output: Path) -> None:
    """Write the JSON (or CSV) and the candidates file as one transaction.

    Raises:
        UserError: A write that failed, naming the file (``--output`` or ``--candidates``); both
            outputs are then as they were.
    """
    from rfmpose.fileio import write_files

    flags = {path: "--output" if path == output else "--candidates" for path in outputs}
    try:
        write_files(outputs)
    except OSError as exc:  # write_files names the target whose write failed
        failed = Path(exc.filename) if exc.filename and Path(exc.filename) in flags else output
        both = "; neither file was replaced" if len(outputs) > 1 else ""
        raise UserError(f"{flags[failed]} {failed}: cannot write it ({exc.strerror or exc}){both}") from None


def candidate_file(cfg: Any, estimator: Any, clouds: list[np.ndarray], poses: list[dict[str, Any]],
                   output: Path) -> dict[Path, bytes]:
    """``OUT.candidates.npz`` of ``--candidates`` (with the depth image's cloud for a ``--depth``
    input): its path and content."""
    from rfmpose.viewer.candidates import CandidateRecorder, candidates_path_of_output

    recorder = CandidateRecorder("predict", estimator.ranker, estimator.keep_ratio, estimator.model)
    for pose, cloud in zip(poses, clouds):
        recorder.add_one(pose, cloud)
    if _get(cfg, "depth") is not None:
        from rfmpose.data.camera import backproject

        depth, intr = depth_and_camera(cfg)
        recorder.frame_points = backproject(depth, depth > 0, intr)
    return {candidates_path_of_output(output): recorder.to_bytes()}
