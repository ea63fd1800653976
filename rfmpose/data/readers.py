"""Readers of the SPD layout's files: depth and mask images, ``_meta.txt``, ``_label.pkl`` and
``mug_meta.pkl``.

Every reader checks what it reads and raises a one-line :class:`rfmpose.errors.UserError`
naming the file and what was expected.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.categories import CATEGORIES
from rfmpose.errors import UserError


def one_line(exc: BaseException) -> str:
    """``Type: message`` of an exception on one line."""
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"


def _open_image(path: Path) -> np.ndarray:
    from PIL import Image

    if not path.exists():
        raise UserError(f"missing file {path}")
    try:
        with Image.open(path) as img:
            return np.array(img)
    except Exception as exc:  # PIL raises several types for truncated or non-image files
        raise UserError(f"cannot read image {path}: {one_line(exc)}") from None


#: How to turn a float depth map in metres into the PNG rfmpose reads (in an error message).
FLOAT_DEPTH_HINT = ("a float depth is usually metres; convert it with "
                    "PIL.Image.fromarray(np.round(depth_m * 1000).astype(np.uint16)).save('depth.png')")
#: The first bytes of a .npy file.
_NPY_MAGIC = b"\x93NUMPY"


def _refuse_arrays(path: Path) -> None:
    """Refuse a NumPy ``.npy`` / ``.npz`` given as a depth image, saying how to convert it."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(_NPY_MAGIC))
    except OSError:
        return  # missing or unreadable: _open_image says so
    if path.suffix.lower() in (".npy", ".npz") or head == _NPY_MAGIC:
        raise UserError(f"depth image {path} is a NumPy array file, not an image; depth must be a single-channel "
                        f"16-bit PNG in millimetres: convert it with d = np.load({str(path)!r}) and "
                        "PIL.Image.fromarray(np.round(d * 1000).astype(np.uint16)).save('depth.png') for metres "
                        "(d.astype(np.uint16) for millimetres)")


def read_depth(path: str | Path, strict: bool = False) -> np.ndarray:
    """Depth in millimetres, ``(H, W)`` uint16.

    A 3-channel CAMERA25 depth PNG encodes ``ch1·256 + ch2`` in OpenCV's BGR order (green·256 +
    red in RGB), with 32001 meaning no measurement (→ 0).

    Args:
        path: The image.
        strict: Also refuse what is almost surely not a depth map although it decodes as one:
            an 8-bit image (at most 255 mm) and a 3-channel image whose blue channel, unused by
            the CAMERA25 encoding, is not empty (a colour photo). ``rfmpose predict`` reads the
            user's ``--depth`` so.

    Raises:
        UserError: Missing or unreadable, a channel count other than 1 or 3, a non-integer
            dtype, values outside 0..65535, or (strict) an 8-bit or colour image.
    """
    expected = "expected a single-channel 16-bit PNG in millimetres (or CAMERA25's 3-channel encoding)"
    try:
        arr = _open_image(Path(path))
    except UserError:
        _refuse_arrays(Path(path))  # a .npy says how to convert it
        raise
    if arr.ndim == 3:
        if arr.shape[2] != 3:
            raise UserError(f"depth image {path} has {arr.shape[2]} channels; {expected}")
        if strict and arr[..., 2].any():
            raise UserError(f"depth image {path} is a colour image (its blue channel, unused by depth "
                            f"encodings, is not empty); {expected}")
        depth = arr[..., 1].astype(np.uint32) * 256 + arr[..., 0].astype(np.uint32)
        depth[depth == 32001] = 0
        return depth.astype(np.uint16)
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.uint8, np.int16):
        hint = f": {FLOAT_DEPTH_HINT}" if arr.dtype.kind == "f" else ""
        raise UserError(f"depth image {path} has dtype {arr.dtype} and shape {arr.shape}; {expected}{hint}")
    if strict and arr.dtype == np.uint8:
        raise UserError(f"depth image {path} is 8-bit (at most 255 mm), likely a visualisation; {expected}")
    if arr.size and arr.dtype in (np.int32, np.int16) and (arr.min() < 0 or arr.max() > 65535):
        raise UserError(f"depth image {path} holds values from {arr.min()} to {arr.max()}; "
                        f"expected millimetres in 0..65535")
    return arr.astype(np.uint16)


def read_mask(path: str | Path) -> np.ndarray:
    """Instance mask ``(H, W)`` uint8 (255 = background); the third channel (BGR) of a
    3-channel mask, as the SPD code reads it.

    Raises:
        UserError: Missing or unreadable, not one, three or four channels, or values that are
            not 8-bit instance ids.
    """
    arr = _open_image(Path(path))
    if arr.ndim == 3:
        if arr.shape[2] not in (3, 4):
            raise UserError(f"mask image {path} has {arr.shape[2]} channels; expected a single-channel "
                            f"8-bit instance mask (255 = background)")
        arr = arr[..., 0]  # BGR channel 2 is the red channel
    if arr.ndim != 2 or arr.dtype.kind not in "biu":
        raise UserError(f"mask image {path} has dtype {arr.dtype} and shape {arr.shape}; expected a "
                        f"single-channel 8-bit instance mask (255 = background)")
    if arr.size and arr.dtype.kind != "b" and (arr.min() < 0 or arr.max() > 255):
        raise UserError(f"mask image {path} holds values up to {arr.max()}; expected 8-bit instance ids "
                        f"(255 = background)")
    return arr.astype(np.uint8)


def read_text_file(path: Path, what: str, expected: str) -> str:
    """The UTF-8 text of ``path`` (a leading BOM dropped).

    Raises:
        UserError: Missing, unreadable, or not UTF-8, naming ``what`` file and ``expected``.
    """
    if not path.exists():
        raise UserError(f"missing file {path}")
    try:
        return path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise UserError(f"{what} file {path} is not UTF-8 text (byte {exc.object[exc.start]:#04x} at "
                        f"offset {exc.start}); expected {expected}") from None
    except OSError as exc:
        raise UserError(f"cannot read {what} file {path}: {one_line(exc)}") from None


def read_meta(path: str | Path) -> list[tuple[int, int, str]]:
    """``(inst_id, class_id, model_name)`` per line; CAMERA's ``synset model_id`` columns are
    joined as ``synset_model_id``.

    Raises:
        UserError: Missing, unreadable or not UTF-8, or a line that is not
            ``inst_id class_id model_name``.
    """
    path = Path(path)
    text = read_text_file(path, "meta", "lines of 'inst_id class_id model_name'")
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (3, 4):
            raise UserError(f"{path}:{n}: expected 'inst_id class_id model_name', got {line!r}")
        try:
            out.append((int(parts[0]), int(parts[1]), "_".join(parts[2:])))
        except ValueError:
            raise UserError(f"{path}:{n}: inst_id and class_id must be integers, got {line!r}") from None
    return out


LABEL_KEYS = ("class_ids", "instance_ids", "model_list", "size", "scales", "rotations", "translations")

#: Per-instance shape of each numeric label entry.
_LABEL_SHAPES = {"size": (3,), "scales": (), "rotations": (3, 3), "translations": (3,)}


def _label_numbers(path: Path, label: dict, key: str, n: int) -> np.ndarray:
    shape = (n, *_LABEL_SHAPES[key])
    try:
        arr = np.asarray(label[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"label file {path}: {key} is not numeric; expected an array of shape {shape}") from None
    if n == 0 and arr.size == 0:
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise UserError(f"label file {path}: {key} has shape {arr.shape}; expected {shape} "
                        f"({n} instances)")
    bad = ~np.isfinite(arr.reshape(n, -1)).all(axis=1)
    if bad.any():
        raise UserError(f"label file {path}: {key} of instance {int(np.argmax(bad))} is NaN or Inf")
    return arr


def _label_ints(path: Path, label: dict, key: str) -> np.ndarray:
    try:
        arr = np.asarray(label[key])
        ok = arr.ndim == 1 and (arr.dtype.kind in "iu" or (arr.dtype.kind == "f" and bool(np.all(arr == np.round(arr)))))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise UserError(f"label file {path}: {key} is {label[key]!r:.80}; expected a list of integers")
    return arr.astype(np.int64)


#: The only Python objects a data pickle (labels, mug meta, detections) may build: numpy arrays,
#: dtypes and scalars, and the built-in sets, bytes and complex numbers. Anything else a pickle
#: names (``os.system``, ...) is refused before it is looked up, so no data file can run code.
_DATA_PICKLE_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode"),
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"), ("builtins", "bytearray"),
    ("__builtin__", "set"), ("__builtin__", "frozenset"), ("__builtin__", "complex"), ("__builtin__", "bytearray"),
})


class _DataUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _DATA_PICKLE_GLOBALS:
            raise pickle.UnpicklingError(f"it names the Python object {module}.{name}, which a data file has no "
                                         "need of (only numpy arrays and built-in values are read)")
        return super().find_class(module, name)


def read_data_pickle(path: str | Path, what: str) -> Any:
    """The content of a dataset's pickle (``what``: "label file", ...), built from plain data only.

    NOCS, SPD and their detections ship their labels as pickles, so rfmpose reads them, but
    through an unpickler that builds numpy arrays and built-in values and nothing else: a pickle
    that names any other Python object (the way a payload runs code) is refused, never run.

    Raises:
        UserError: Missing, unreadable, or naming a Python object other than plain data.
    """
    path = Path(path)
    if not path.exists():
        raise UserError(f"missing file {path}")
    try:
        with open(path, "rb") as f:
            return _DataUnpickler(f).load()
    except Exception as exc:  # UnpicklingError, UnicodeDecodeError, EOFError, ...
        raise UserError(f"cannot read {what} {path}: {one_line(exc)}") from None


#: A frame's label file, in the order looked for: a synthetic world's JSON, then SPD's pickle.
LABEL_SUFFIXES = ("_label.json", "_label.pkl")


def label_file(prefix: str | Path) -> Path | None:
    """The label file of frame ``prefix`` (``…/NNNN``): ``NNNN_label.json`` (what ``rfmpose data
    synth`` writes) or ``NNNN_label.pkl`` (SPD's, and worlds written before), or None."""
    for suffix in LABEL_SUFFIXES:
        path = Path(f"{prefix}{suffix}")
        if path.is_file():
            return path
    return None


def read_frame_label(prefix: str | Path) -> dict[str, Any]:
    """The label of frame ``prefix`` (:func:`label_file`, :func:`read_label`).

    Raises:
        UserError: The frame has no label file, or it does not read.
    """
    path = label_file(prefix)
    if path is None:
        raise UserError(f"missing file {prefix}_label.json (or SPD's {Path(str(prefix)).name}_label.pkl)")
    return read_label(path)


def label_json(label: dict[str, Any]) -> str:
    """The ``_label.json`` text of a label dict (every array as nested lists)."""
    import json

    return json.dumps({k: np.asarray(v).tolist() if isinstance(v, np.ndarray) else v for k, v in label.items()})


def read_label_data(path: str | Path) -> Any:
    """The content of a label file, ``_label.json`` or ``_label.pkl`` (plain data only), unchecked.

    Raises:
        UserError: Missing, or it does not read.
    """
    import json

    path = Path(path)
    if path.suffix != ".json":
        return read_data_pickle(path, "label file")
    if not path.exists():
        raise UserError(f"missing file {path}")
    try:
        label = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UserError(f"cannot read label file {path}: {one_line(exc)}") from None
    if isinstance(label, dict):
        for key in ("size", "scales", "rotations", "translations", "poses", "bboxes"):
            if isinstance(label.get(key), list):
                try:
                    label[key] = np.asarray(label[key], np.float64)
                except (TypeError, ValueError):
                    pass  # left as it is: the checks below name the key
    return label


def read_label(path: str | Path) -> dict[str, Any]:
    """A frame's label: SPD's ``_label.pkl`` or a synthetic world's ``_label.json`` (the same keys),
    a dict with one entry per instance in every key of :data:`LABEL_KEYS` (and
    ``handle_visibility``, default all visible).

    A pickle is read as plain data only (:func:`read_data_pickle`). The numeric entries come back as arrays: ``instance_ids`` and ``class_ids``
    ``(n,)`` int64, ``size`` ``(n, 3)``, ``scales`` ``(n,)``, ``rotations`` ``(n, 3, 3)``,
    ``translations`` ``(n, 3)`` float64.

    Raises:
        UserError: Missing, unreadable, not a dict, a missing key, entries of different
            lengths, wrong shapes or types, NaN/Inf, a non-positive scale, or a class id
            outside the NOCS classes 1..6.
    """
    path = Path(path)
    label = read_label_data(path)
    if not isinstance(label, dict) or any(k not in label for k in LABEL_KEYS):
        missing = [k for k in LABEL_KEYS if not isinstance(label, dict) or k not in label]
        raise UserError(f"label file {path} lacks keys {', '.join(missing)}")
    label = dict(label)
    instance_ids = _label_ints(path, label, "instance_ids")
    n = len(instance_ids)
    label.setdefault("handle_visibility", [1] * n)
    for key in (*LABEL_KEYS, "handle_visibility"):
        try:
            count = len(label[key])
        except TypeError:
            count = None
        if count != n:
            raise UserError(f"label file {path}: {key} has {'no length' if count is None else f'{count} entries'} "
                            f"but instance_ids has {n}")
    label["instance_ids"] = instance_ids
    classes = _label_ints(path, label, "class_ids")
    wrong = (classes < 1) | (classes > len(CATEGORIES))
    if wrong.any():
        j = int(np.argmax(wrong))
        names = ", ".join(f"{i + 1}={c}" for i, c in enumerate(CATEGORIES))
        raise UserError(f"label file {path}: class_ids[{j}]={classes[j]} is not a NOCS class; expected {names}")
    label["class_ids"] = classes
    for key in _LABEL_SHAPES:
        label[key] = _label_numbers(path, label, key, n)
    if (label["scales"] <= 0).any():
        j = int(np.argmax(label["scales"] <= 0))
        raise UserError(f"label file {path}: scales[{j}]={label['scales'][j]}; expected a positive scale")
    return label


def load_mug_meta(path: str | Path | None) -> dict | None:
    """SPD's ``mug_meta.pkl`` (model name → (T0 (3,), s0)), or None.

    Raises:
        UserError: Missing, unreadable, or not a dict of ``(T0, s0)`` pairs.
    """
    if path is None:
        return None
    path = Path(path)
    if not path.exists():
        raise UserError(f"missing file {path} (SPD's obj_models/mug_meta.pkl)")
    meta = read_data_pickle(path, "mug meta file")
    if not isinstance(meta, dict):
        raise UserError(f"mug meta file {path} holds a {type(meta).__name__}; expected a dict of "
                        f"model name -> (T0, s0)")
    out = {}
    for model, value in meta.items():
        try:
            T0, s0 = np.asarray(value[0], np.float64).reshape(3), float(value[1])
            ok = bool(np.isfinite(T0).all()) and np.isfinite(s0) and s0 > 0
        except (TypeError, ValueError, IndexError, KeyError):
            ok = False
        if not ok:
            raise UserError(f"mug meta file {path}: entry {model!r} is {value!r:.80}; expected (T0 (3,), s0 > 0)")
        out[model] = (T0, s0)
    return out
