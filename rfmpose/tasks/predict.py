"""``rfmpose predict``: poses of point clouds read from files, written as JSON.

Inputs (``cfg.predict.*``, set by the CLI flags):

- ``--input F.npz`` holding ``points`` ``(M, N, 3)`` and ``category`` ``(M,)`` strings (or
  ``--category NAME`` for all of them when the file has no ``category``);
- ``--input F.npy`` (``(N, 3)``, or ``(M, N, 3)``) or ``--input F.ply`` with ``--category NAME``;
- ``--depth D.png --mask M.png --intrinsics fx,fy,cx,cy|FILE --category NAME [--instance ID]``:
  the cloud is the back-projection of the mask ∧ depth > 0 pixels (depth in millimetres). A
  binary mask (values in {0, 1} or {0, 255}) selects its non-zero pixels; an instance mask
  (NOCS style, 255 = background) selects ``--instance ID``, which may be left out when the mask
  holds one instance only.

Output (``--output F.json``, written atomically): a list with one entry per object in input
order, ``{"index", "category", "R" (3×3), "t" (3)}`` plus ``"size"`` when the model predicts
one. Every bad input raises :class:`rfmpose.errors.UserError` before the output is touched.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.config import to_plain as _plain
from rfmpose.errors import UserError

POINT_SUFFIXES = (".npz", ".npy", ".ply")


def _get(cfg: Any, key: str, default: Any = None) -> Any:
    section = cfg.get("predict") if hasattr(cfg, "get") else None
    value = section.get(key) if section is not None and hasattr(section, "get") else None
    return default if value is None else value


def parse_intrinsics(value: str) -> Any:
    """Pinhole intrinsics from ``"fx,fy,cx,cy"`` or a file.

    A file is JSON (``{"fx", "fy", "cx", "cy"}`` or ``{"K": 3×3}``) or text holding four numbers
    ``fx fy cx cy`` or a 3×3 matrix.

    Raises:
        UserError: Unreadable, or not four positive focal lengths / finite centres.
    """
    from rfmpose.data.nocs import Intrinsics

    text = str(value).strip()
    path = Path(text).expanduser()
    source = f"--intrinsics {text}"
    numbers: list[float] | None = None
    if path.is_file():
        try:
            content = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise UserError(f"{source}: cannot read the file ({type(exc).__name__}: {exc})") from None
        if path.suffix.lower() == ".json":
            try:
                obj = json.loads(content)
                if isinstance(obj, dict) and "K" in obj:
                    k = np.asarray(obj["K"], dtype=float).reshape(3, 3)
                    numbers = [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]
                elif isinstance(obj, dict):
                    numbers = [float(obj[key]) for key in ("fx", "fy", "cx", "cy")]
                else:
                    numbers = [float(v) for v in obj]
            except (ValueError, KeyError, TypeError) as exc:
                raise UserError(f"{source}: expected JSON with fx, fy, cx, cy or a 3x3 K "
                                f"({type(exc).__name__}: {exc})") from None
        else:
            try:
                flat = [float(v) for v in content.replace(",", " ").split()]
            except ValueError:
                raise UserError(f"{source}: expected 4 numbers (fx fy cx cy) or a 3x3 matrix") from None
            if len(flat) == 9:
                numbers = [flat[0], flat[4], flat[2], flat[5]]
            else:
                numbers = flat
    else:
        try:
            numbers = [float(v) for v in text.split(",")]
        except ValueError:
            raise UserError(f"{source}: expected fx,fy,cx,cy (four numbers) or an existing "
                            f".txt/.json file") from None
    if numbers is None or len(numbers) != 4:
        raise UserError(f"{source}: expected 4 values fx,fy,cx,cy, got {0 if numbers is None else len(numbers)}")
    fx, fy, cx, cy = numbers
    if not all(np.isfinite(numbers)) or fx <= 0 or fy <= 0:
        raise UserError(f"{source}: fx and fy must be positive and all values finite, got {numbers}")
    return Intrinsics(fx, fy, cx, cy)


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


#: PLY scalar types → NumPy dtype codes.
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def _load_ply(path: Path) -> list[np.ndarray]:
    """The ``x, y, z`` vertex properties of an ASCII or binary .ply, checked against the header's
    vertex count (a truncated file is an error, not a cloud padded with zeros)."""
    def fail(why: str) -> UserError:
        return UserError(f"--input {path}: {why}")

    try:
        data = path.read_bytes()
    except OSError as exc:
        raise fail(f"cannot read the .ply ({exc.strerror or exc})") from None
    end = data.find(b"end_header")
    newline = data.find(b"\n", end)
    if not data.startswith(b"ply") or end < 0 or newline < 0:
        raise fail("not a .ply file (expected a 'ply' ... 'end_header' header)")
    fmt, elements = None, []  # elements: [name, count, [(property, type or None for lists)]]
    try:
        for line in data[:end].decode("ascii").splitlines()[1:]:
            parts = line.split()
            if not parts or parts[0] in ("comment", "obj_info"):
                continue
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                elements.append([parts[1], int(parts[2]), []])
            elif parts[0] == "property":
                elements[-1][2].append((parts[-1], None if parts[1] == "list" else _PLY_TYPES[parts[1]]))
    except (UnicodeDecodeError, ValueError, IndexError, KeyError) as exc:
        raise fail(f"malformed .ply header ({type(exc).__name__}: {exc})") from None
    if fmt not in _PLY_FORMATS:
        raise fail(f"unsupported .ply format {fmt!r}; expected one of {', '.join(_PLY_FORMATS)}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise fail("the .ply has no vertex element")
    before = elements[: names.index("vertex")]
    _, count, props = elements[names.index("vertex")]
    if any(t is None for e in (*before, elements[names.index("vertex")]) for _, t in e[2]):
        raise fail("unsupported .ply layout (list properties before or in the vertices); save the cloud as .npy")
    if not {"x", "y", "z"} <= {n for n, _ in props}:
        raise fail(f"the .ply vertices have properties {', '.join(n for n, _ in props) or 'none'}; expected x, y, z")
    body = data[newline + 1:]
    endian = _PLY_FORMATS[fmt]
    if endian is None:
        skip = sum(e[1] for e in before)
        rows = [r.split()[: len(props)] for r in body.decode("ascii", "replace").splitlines()[skip: skip + count]]
        complete = len(rows) - (1 if rows and len(rows[-1]) != len(props) else 0)
        if complete != count:
            raise fail(f"the .ply declares {count} vertices but holds {complete}; the file is truncated")
        try:
            table = np.array(rows, dtype=np.float64).reshape(count, len(props))
        except ValueError:
            raise fail(f"the .ply's vertex lines are not {len(props)} numbers each; the file is corrupt") from None
        columns = {n: table[:, i] for i, (n, _) in enumerate(props)}
    else:
        dtype = np.dtype([(n, endian + t) for n, t in props])
        offset = sum(e[1] * np.dtype([(n, endian + t) for n, t in e[2]]).itemsize for e in before)
        have = max(0, (len(body) - offset) // dtype.itemsize) if dtype.itemsize else 0
        if have < count:
            raise fail(f"the .ply declares {count} vertices but holds {have}; the file is truncated")
        columns = np.frombuffer(body, dtype, count, offset)
    return [np.stack([np.asarray(columns[k], np.float64) for k in ("x", "y", "z")], axis=1)]


def _load_depth_mask(cfg: Any) -> np.ndarray:
    from rfmpose.data.nocs import backproject, read_depth, read_mask

    depth_path, mask_path = _get(cfg, "depth"), _get(cfg, "mask")
    intr_text = _get(cfg, "intrinsics")
    missing = [flag for flag, v in (("--depth", depth_path), ("--mask", mask_path),
                                    ("--intrinsics", intr_text)) if v is None]
    if missing:
        raise UserError(f"a depth input needs --depth, --mask and --intrinsics; missing {', '.join(missing)}")
    intr = parse_intrinsics(str(intr_text))
    depth = read_depth(Path(str(depth_path)).expanduser(), strict=True)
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
        out.append(rec)
    return out


def run(cfg: Any) -> int:
    """Estimate poses for ``cfg.predict`` and write them to ``cfg.predict.output``.

    Raises:
        UserError: Bad flags, input, category or checkpoint; nothing is written then.
    """
    from rfmpose.api import PoseEstimator, validate_inputs
    from rfmpose.fileio import write_json

    output = _get(cfg, "output")
    if output is None:
        raise UserError("no --output FILE.json given")
    output = Path(str(output)).expanduser()
    if output.is_dir():
        raise UserError(f"--output {output} is a folder; expected a .json file path")
    clouds, categories = load_inputs(cfg)
    clouds, categories = validate_inputs(clouds, categories)
    if cfg.get("torch_threads"):
        import torch

        torch.set_num_threads(int(cfg.torch_threads))
    sampling = cfg.get("sampling") or {}
    ckpt = _get(cfg, "ckpt", cfg.get("ckpt"))
    try:
        num_candidates = int(sampling.get("num_candidates", 50))
        steps = int(sampling.get("steps", 20))
        keep_ratio = float(sampling.get("keep_ratio", 0.6))
        seed = int(cfg.get("seed", 0) or 0)
    except (TypeError, ValueError) as exc:
        raise UserError(f"sampling settings: {exc}") from None
    existing = output.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent  # the output's folders are created when it is written
    if not existing.is_dir() or not os.access(existing, os.W_OK):
        raise UserError(f"--output {output}: cannot create it under {existing} (not a writable folder)")
    estimator = PoseEstimator.from_checkpoint(
        ckpt, device=str(_get(cfg, "device", "cpu")), num_candidates=num_candidates, steps=steps,
        keep_ratio=keep_ratio, seed=seed, ranker=_plain(cfg.get("ranker")),
        aggregator=_plain(cfg.get("aggregator")),
    )
    poses = estimator.estimate_batch(clouds, categories)
    try:
        write_json(output, records(poses))
    except OSError as exc:
        raise UserError(f"--output {output}: cannot write ({exc.strerror or exc})") from None
    print(f"rfmpose predict: {len(poses)} pose(s) -> {output}")
    return 0
