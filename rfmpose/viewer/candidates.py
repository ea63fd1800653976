"""The candidates file: every object's K candidate poses, their scores and what the ranker kept.

``rfmpose eval eval.save_candidates=true`` writes ``candidates.npz`` into its run folder (entry
``i`` is line ``i`` of ``predictions.jsonl``); ``rfmpose predict --candidates`` writes
``<output>.candidates.npz`` next to its JSON (entry ``i`` is the output's ``index`` ``i``).
``rfmpose view`` reads them. Arrays (float32 unless noted):

- ``R (n, K, 3, 3)``, ``t (n, K, 3)``: the candidates (object → camera, metres);
- ``keep_rot``, ``keep_trans (n, K)`` bool: the ranker's top ρ for rotation and translation;
- ``score_rot``, ``score_trans (n, K)``: the scores it ranked by (higher is better), NaN when it
  read none (``ranker=none``, ``random``, or ``auto`` without a critic);
- ``points (P, 3)``, ``offsets (n + 1,)`` int64: object ``i``'s cloud is
  ``points[offsets[i]:offsets[i + 1]]`` (the points the model saw);
- ``frame_points (M, 3)``: only from ``predict --depth``: the whole depth image's cloud;
- ``info``: a JSON string: ``version``, ``source`` (eval | predict), ``ranker`` (its class),
  ``score`` (``value``: the critic's V_rot / V_trans; ``scorer``: the scorer's s_rot / s_trans; ``box_fit``; ``oracle``: minus the true
  errors; null: none), ``keep_ratio``, ``num_candidates``.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.errors import UserError

CANDIDATES_FILE = "candidates.npz"
FORMAT_VERSION = 1
ARRAYS = ("R", "t", "keep_rot", "keep_trans", "score_rot", "score_trans", "points", "offsets")
#: Points kept of each object's cloud (a larger one, e.g. a whole .ply, is subsampled).
MAX_CLOUD_POINTS = 4096
#: Points kept of a depth image's cloud.
MAX_FRAME_POINTS = 100_000


def candidates_path_of_output(output: str | Path) -> Path:
    """Where ``rfmpose predict --candidates --output OUT.json`` writes its candidates."""
    output = Path(output)
    return output.with_name(output.stem + ".candidates.npz")


def score_kind(ranker: Any, model: Any = None) -> str | None:
    """What a ranker ranks by: ``box_fit``, ``oracle``, ``value`` (the critic), ``scorer`` or None;
    for ``auto``, what it ranks ``model``'s candidates by
    (:func:`~rfmpose.inference.pipeline.score_source`)."""
    from rfmpose.inference.pipeline import score_source

    source = score_source(ranker, model)
    return "oracle" if source == "ground_truth" else source


def _numpy(x: Any, dtype: Any = np.float32) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy() if dtype is not bool else x.detach().cpu().numpy()
    return np.asarray(x).astype(dtype)


class CandidateRecorder:
    """Collects the candidates of estimates (batched or one by one) and writes the file.

    Args:
        source: ``eval`` or ``predict``.
        ranker: The ranker the estimates used (for the file's ``info``).
        keep_ratio: ρ.
        model: The :class:`~rfmpose.models.pose_model.PoseModel` the estimates came from (what
            ``auto`` ranked by depends on it).
    """

    def __init__(self, source: str, ranker: Any, keep_ratio: float, model: Any = None) -> None:
        self.source, self.keep_ratio = source, float(keep_ratio)
        self.info: dict[str, Any] = {"version": FORMAT_VERSION, "source": source,
                                     "ranker": type(ranker).__name__, "score": score_kind(ranker, model),
                                     "keep_ratio": self.keep_ratio}
        self.parts: dict[str, list[np.ndarray]] = {k: [] for k in ARRAYS if k != "offsets"}
        self.counts: list[int] = []
        self.frame_points: np.ndarray | None = None

    def add(self, out: Mapping[str, Any], points: Any) -> None:
        """Record a batch: ``out`` holds ``candidates_*`` arrays ``(B, K, ...)`` (from
        ``estimate_samples(batch, return_candidates=True)``), ``points`` the clouds ``(B, N, 3)``
        (or a list of ``(N_i, 3)``).

        Raises:
            UserError: ``out`` has no candidates (an estimator that cannot return them).
        """
        if "candidates_R" not in out or "candidates_keep_rot" not in out:
            raise UserError(f"the {self.source} estimator returned no candidates (a baseline?); saving "
                            "candidates needs a trained rfmpose checkpoint")
        R = _numpy(out["candidates_R"])
        b, k = R.shape[:2]
        self.parts["R"].append(R)
        self.parts["t"].append(_numpy(out["candidates_t"]))
        for key in ("keep_rot", "keep_trans"):
            self.parts[key].append(_numpy(out[f"candidates_{key}"]) > 0.5)
        for key in ("score_rot", "score_trans"):
            value = out.get(f"candidates_{key}")
            self.parts[key].append(np.full((b, k), np.nan, np.float32) if value is None else _numpy(value))
        for cloud in points:
            cloud = _numpy(cloud).reshape(-1, 3)
            if len(cloud) > MAX_CLOUD_POINTS:
                cloud = cloud[np.random.default_rng(0).choice(len(cloud), MAX_CLOUD_POINTS, replace=False)]
            self.parts["points"].append(cloud)
            self.counts.append(len(cloud))
        self.info["num_candidates"] = int(k)

    def add_one(self, item: Mapping[str, Any], points: Any) -> None:
        """Record one object of :meth:`rfmpose.api.PoseEstimator.estimate_batch` (``candidates_*``
        arrays without the batch axis) with its cloud ``(N, 3)``."""
        batched = {key: _numpy(value)[None] for key, value in item.items() if key.startswith("candidates_")}
        self.add(batched, [points])

    def arrays(self) -> dict[str, np.ndarray]:
        """The file's arrays (see the module docstring)."""
        if not self.counts:
            raise UserError(f"no candidates were recorded by {self.source}")
        out = {key: np.concatenate(parts) for key, parts in self.parts.items()}
        if np.isnan(out["score_rot"]).all():
            self.info["score"] = None  # e.g. `auto` on a model without a critic: it kept them all
        out["offsets"] = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        if self.frame_points is not None:
            frame = np.asarray(self.frame_points, np.float32).reshape(-1, 3)
            if len(frame) > MAX_FRAME_POINTS:
                frame = frame[np.random.default_rng(0).choice(len(frame), MAX_FRAME_POINTS, replace=False)]
            out["frame_points"] = frame
        return out

    def to_bytes(self) -> bytes:
        """The file's content (a compressed ``.npz``)."""
        import io

        buffer = io.BytesIO()
        np.savez_compressed(buffer, info=np.array(json.dumps(self.info)), **self.arrays())
        return buffer.getvalue()

    def save(self, path: str | Path) -> Path:
        """Write the file (atomically); returns its path."""
        from rfmpose.fileio import write_files

        path = Path(path)
        write_files({path: self.to_bytes()})
        return path


@dataclass
class CandidateSet:
    """The candidates of one object, as read from the file.

    Attributes:
        R: ``(K, 3, 3)`` rotations.
        t: ``(K, 3)`` translations (m).
        keep_rot: ``(K,)`` bool, kept for the rotation.
        keep_trans: ``(K,)`` bool, kept for the translation.
        score_rot: ``(K,)`` scores of the rotation ranking, or None.
        score_trans: ``(K,)`` scores of the translation ranking, or None.
    """

    R: np.ndarray
    t: np.ndarray
    keep_rot: np.ndarray
    keep_trans: np.ndarray
    score_rot: np.ndarray | None
    score_trans: np.ndarray | None


@dataclass
class CandidateFile:
    """A read candidates file.

    Attributes:
        info: The ``info`` dict.
        candidates: One :class:`CandidateSet` per object.
        clouds: One ``(N_i, 3)`` cloud per object.
        frame_points: The depth image's cloud (``predict --depth``), or None.
    """

    info: dict[str, Any]
    candidates: list[CandidateSet]
    clouds: list[np.ndarray]
    frame_points: np.ndarray | None


#: The fields of ``info`` the reader checks, with their JSON types (any may be missing).
INFO_FIELDS: dict[str, tuple[tuple[type, ...], str]] = {
    "version": ((int,), "an integer"),
    "source": ((str,), "a string"),
    "ranker": ((str,), "a string"),
    "score": ((str, type(None)), "a string or null"),
    "keep_ratio": ((int, float, type(None)), "a number or null"),
    "num_candidates": ((int,), "an integer"),
}


def _check_info(path: Path, info: dict[str, Any], expected: str) -> None:
    """Refuse an ``info`` field of the wrong JSON type (one line naming the field)."""
    for key, (types, what) in INFO_FIELDS.items():
        value = info.get(key)
        if key in info and (not isinstance(value, types) or isinstance(value, bool)):
            shown = json.dumps(value)
            shown = shown if len(shown) <= 40 else shown[:37] + "..."
            raise UserError(f"{path}: its info's {key} is {shown}; expected {what} in {expected}")


def _scores(values: np.ndarray) -> np.ndarray | None:
    return None if np.isnan(values).all() else values


def _check_shapes(path: Path, arrays: dict[str, np.ndarray], expected: str) -> None:
    """Refuse arrays that do not fit together (one line naming the first that does not)."""
    R = arrays["R"]
    if R.ndim != 4 or R.shape[2:] != (3, 3):
        raise UserError(f"{path}: R has shape {R.shape}, expected (n, K, 3, 3); expected {expected}")
    n, k = R.shape[:2]
    shapes = {"t": (n, k, 3), "keep_rot": (n, k), "keep_trans": (n, k), "score_rot": (n, k), "score_trans": (n, k)}
    for key, shape in shapes.items():
        if arrays[key].shape != shape:
            raise UserError(f"{path}: {key} has shape {arrays[key].shape}, expected {shape}; expected {expected}")
    offsets, points = arrays["offsets"], arrays["points"]
    if (offsets.shape != (n + 1,) or points.ndim != 2 or points.shape[1:] != (3,) or int(offsets[0]) != 0
            or np.any(np.diff(offsets) < 0) or int(offsets[-1]) != len(points)):
        raise UserError(f"{path}: offsets {offsets.shape} do not index points {points.shape} for {n} objects; "
                        f"expected {expected}")


def read_candidates(path: str | Path) -> CandidateFile:
    """Read a candidates file.

    Raises:
        UserError: Missing, unreadable, or without the arrays of the format.
    """
    path = Path(path)
    expected = "a candidates.npz written by `rfmpose eval eval.save_candidates=true` or `rfmpose predict --candidates`"
    if not path.is_file() or not zipfile.is_zipfile(path):
        raise UserError(f"{path} is not readable as {expected}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except Exception as exc:  # truncated archive, bad member
        raise UserError(f"{path}: cannot read it ({type(exc).__name__}: {exc}); expected {expected}") from None
    missing = [key for key in (*ARRAYS, "info") if key not in arrays]
    if missing:
        raise UserError(f"{path} has no {', '.join(missing)}; expected {expected}")
    try:
        info = json.loads(str(arrays["info"]))
    except ValueError as exc:
        raise UserError(f"{path}: its info is not JSON ({exc}); expected {expected}") from None
    if not isinstance(info, dict):
        raise UserError(f"{path}: its info is {type(info).__name__}, not a JSON object; expected {expected}")
    _check_info(path, info, expected)
    _check_shapes(path, arrays, expected)
    offsets = arrays["offsets"]
    sets = [CandidateSet(arrays["R"][i], arrays["t"][i], arrays["keep_rot"][i], arrays["keep_trans"][i],
                         _scores(arrays["score_rot"][i]), _scores(arrays["score_trans"][i]))
            for i in range(len(arrays["R"]))]
    clouds = [arrays["points"][offsets[i]:offsets[i + 1]] for i in range(len(offsets) - 1)]
    return CandidateFile(info, sets, clouds, arrays.get("frame_points"))
