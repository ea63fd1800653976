"""A run folder read into a scene description (NumPy only; nothing here imports viser).

:func:`rfmpose.viewer.runs.load_run` reads what ``rfmpose eval`` (``predictions.jsonl`` + ``candidates.npz``),
``rfmpose predict --candidates`` (``OUT.json`` + ``OUT.candidates.npz``) and ``rfmpose track``
(``track.jsonl`` + ``summary.json``, :mod:`rfmpose.viewer.tracks`) write into a :class:`RunView`:
frames, and in each the objects with their estimated and true poses, errors, clouds and
candidates. Depth clouds are read when a frame is shown (:meth:`RunView.frame_cloud`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.categories import HANDLE_CATEGORY, SYMMETRIC_CATEGORIES
from rfmpose.data.camera import Intrinsics
from rfmpose.errors import UserError
from rfmpose.viewer.candidates import CANDIDATES_FILE, CandidateSet, candidates_path_of_output, read_candidates
from rfmpose.viewer.frames import MAX_FRAME_POINTS, FrameCloud, find_frame, intrinsics_of, read_frame_cloud

EVAL_FILE = "predictions.jsonl"
TRACK_FILE = "track.jsonl"

#: Candidates within this angle of each other belong to one mode (the ``mode`` aggregator's).
MODE_BANDWIDTH_DEG = 45.0


@dataclass
class Pose:
    """A box pose: ``R (3, 3)`` object → camera, ``t (3,)`` metres, ``size (3,)`` sides or None."""

    R: np.ndarray
    t: np.ndarray
    size: np.ndarray | None = None


@dataclass
class ObjectView:
    """One object of a frame.

    Attributes:
        index: Its line in ``predictions.jsonl`` / index in predict's output / key in a track.
        name: What the viewer calls it (``mug #3``).
        category: Its category.
        estimate: The estimated pose.
        truth: The ground-truth pose, or None.
        rot_err: Rotation error (°), or None without ground truth.
        trans_err: Translation error (cm), or None.
        cloud: ``(N, 3)`` points of the object, or None.
        candidates: Its candidates, or None.
        symmetric: Whether its rotation about y is unobservable (errors ignore it).
        status: ``estimate``; in a track ``track``, ``init`` or ``lost``.
        reinit: Tracking: re-initialised in this frame after being lost.
        slot: Which colour it gets: its place in its frame (a track: its instance's).
    """

    index: int
    name: str
    category: str
    estimate: Pose
    truth: Pose | None = None
    rot_err: float | None = None
    trans_err: float | None = None
    cloud: np.ndarray | None = None
    candidates: CandidateSet | None = None
    symmetric: bool = False
    status: str = "estimate"
    reinit: bool = False
    slot: int = 0

    def failed(self, max_rot_err: float, max_trans_err: float) -> bool:
        """Whether its error is over either threshold (False without ground truth)."""
        if self.rot_err is None or self.trans_err is None:
            return False
        return self.rot_err > max_rot_err or self.trans_err > max_trans_err

    def box_size(self) -> np.ndarray:
        """Sides of the estimated box: the predicted size, else the true one, else the extent of
        the cloud in the estimated frame (5th to 95th percentile)."""
        if self.estimate.size is not None:
            return self.estimate.size
        if self.truth is not None and self.truth.size is not None:
            return self.truth.size
        if self.cloud is not None and len(self.cloud):
            local = (self.cloud - self.estimate.t) @ self.estimate.R
            low, high = np.percentile(local, [5, 95], axis=0)
            return np.maximum(high - low, 0.01)
        return np.full(3, 0.1)


@dataclass
class FrameView:
    """One frame: its id, where its depth image is (or None) and its objects."""

    frame_id: str
    prefix: Path | None
    objects: list[ObjectView] = field(default_factory=list)


@dataclass
class RunView:
    """What ``rfmpose view`` shows of a run.

    Attributes:
        kind: ``eval``, ``predict`` or ``track``.
        path: The run folder (or predict's JSON).
        title: One line naming the run.
        frames: Its frames, in order.
        summary: Markdown lines of the run's accuracy.
        score_kind: What the candidates are ranked by (``value``, ``scorer``, ``box_fit``, ``oracle``) or None.
        keep_ratio: ρ of the ranker, or None.
        notes: Things the viewer could not show, and why.
        frame_points: predict ``--depth``: the depth image's cloud.
        track: Tracking runs: :class:`rfmpose.viewer.tracks.TrackData`.
        max_frame_points: Most points of a depth cloud sent to the browser.
    """

    kind: str
    path: Path
    title: str
    frames: list[FrameView]
    summary: list[str] = field(default_factory=list)
    score_kind: str | None = None
    keep_ratio: float | None = None
    notes: list[str] = field(default_factory=list)
    frame_points: np.ndarray | None = None
    track: Any = None
    max_frame_points: int = MAX_FRAME_POINTS
    _clouds: dict[int, FrameCloud | None] = field(default_factory=dict, repr=False)

    def objects(self) -> list[ObjectView]:
        """Every object of every frame (a track's: of the frames read so far)."""
        return [o for f in self.frames for o in f.objects]

    def has_errors(self) -> bool:
        """Whether the run knows the errors of its estimates (it had ground truth)."""
        if self.track is not None:
            return any(r.get("rot_err") is not None for rs in self.track.by_frame.values() for r in rs)
        return any(o.rot_err is not None for o in self.objects())

    def frame_cloud(self, i: int) -> FrameCloud | None:
        """The depth cloud of frame ``i`` (read once), or None where there is no depth image."""
        if i not in self._clouds:
            frame = self.frames[i]
            if self.frame_points is not None:
                step = max(1, int(np.ceil(len(self.frame_points) / self.max_frame_points)))
                self._clouds[i] = FrameCloud(self.frame_points[::step], None)
            elif frame.prefix is None:
                self._clouds[i] = None
            else:
                self._clouds[i] = read_frame_cloud(frame.prefix, self.intrinsics(frame), self.max_frame_points)
        return self._clouds[i]

    def intrinsics(self, frame: FrameView) -> Intrinsics:
        """The intrinsics of a frame (from its id)."""
        return intrinsics_of(frame.frame_id)


def is_symmetric(category: str, handle_visible: bool = True) -> bool:
    """Whether a category's rotation about its y axis is unobservable (a mug's with its handle
    hidden)."""
    return category in SYMMETRIC_CATEGORIES or (category == HANDLE_CATEGORY and not handle_visible)


def rotation_distances(R: np.ndarray, symmetric: bool) -> np.ndarray:
    """Pairwise angles (°) ``(K, K)`` between rotations ``(K, 3, 3)``: geodesic, or between the y
    axes for a symmetric object."""
    if symmetric:
        cos = np.einsum("ai,bi->ab", R[:, :, 1], R[:, :, 1])
    else:
        cos = (np.einsum("aij,bij->ab", R, R) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def candidate_modes(R: np.ndarray, symmetric: bool, bandwidth_deg: float = MODE_BANDWIDTH_DEG) -> list[np.ndarray]:
    """The modes of candidate rotations ``(K, 3, 3)``, largest first: repeatedly the candidate
    with the most others within ``bandwidth_deg`` and those others; each mode is an index array."""
    near = rotation_distances(np.asarray(R, np.float64), symmetric) <= bandwidth_deg
    left = np.ones(len(R), bool)
    modes = []
    while left.any():
        counts = (near & left[None, :]).sum(1) * left
        centre = int(np.argmax(counts))
        members = np.nonzero(near[centre] & left)[0]
        modes.append(members)
        left[members] = False
    return modes


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The lines of a JSON-lines file.

    Raises:
        UserError: Unreadable, or a line that is not a JSON object (naming its number).
    """
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read it ({type(exc).__name__}: {exc})") from None
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise UserError(f"{path}:{n}: not JSON ({exc.msg}); expected one JSON object per line") from None
        if not isinstance(rec, dict):
            raise UserError(f"{path}:{n}: expected a JSON object, got {type(rec).__name__}")
        out.append(rec)
    return out


def read_json(path: Path, what: str) -> Any:
    """A JSON file, or a one-line error naming it and what it should be."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: cannot read it as JSON ({type(exc).__name__}: {exc}); expected {what}") from None


def _array(rec: dict[str, Any], key: str, shape: tuple[int, ...], where: str) -> np.ndarray | None:
    if rec.get(key) is None:
        return None
    try:
        return np.asarray(rec[key], np.float64).reshape(shape)
    except (TypeError, ValueError):
        raise UserError(f"{where}: {key} is not a {'x'.join(map(str, shape))} array of numbers") from None


def _pose(rec: dict[str, Any], suffix: str, where: str) -> Pose | None:
    R, t = _array(rec, f"R{suffix}", (3, 3), where), _array(rec, f"t{suffix}", (3,), where)
    if R is None or t is None:
        return None
    return Pose(R, t, _array(rec, f"size{suffix}", (3,), where))


def _data_root(run: Path) -> Any:
    """``data.root`` of an eval run: from ``metrics.json``'s resolved config, else ``config.yaml``."""
    metrics = run / "metrics.json"
    if metrics.is_file():
        cfg = read_json(metrics, "the metrics.json of rfmpose eval").get("config") or {}
        root = (cfg.get("data") or {}).get("root")
        if root:
            return root
    config = run / "config.yaml"
    if config.is_file():
        import yaml

        cfg = yaml.safe_load(config.read_text(encoding="utf-8")) or {}
        return (cfg.get("data") or {}).get("root")
    return None


def _candidate_file(path: Path, count: int, hint: str) -> Any:
    if not path.is_file():
        raise UserError(hint)
    cands = read_candidates(path)
    if len(cands.candidates) != count:
        raise UserError(f"{path} holds {len(cands.candidates)} objects but the run has {count}; it belongs "
                        "to another run (re-run with the candidates flag to write both together)")
    return cands


def load_eval(run: Path) -> RunView:
    """An ``rfmpose eval`` run folder (:func:`load_run`)."""
    records = read_jsonl(run / EVAL_FILE)
    metrics = read_json(run / "metrics.json", "the metrics.json of rfmpose eval") \
        if (run / "metrics.json").is_file() else {}
    ckpt = metrics.get("ckpt") or "CKPT"
    cands = _candidate_file(run / CANDIDATES_FILE, len(records),
                            f"{run} has no {CANDIDATES_FILE} (eval writes the candidates only when asked); "
                            f"re-run the evaluation with eval.save_candidates=true: rfmpose eval ckpt={ckpt} "
                            "eval.save_candidates=true [your other overrides]")
    root = _data_root(run)
    frames: dict[str, FrameView] = {}
    for i, rec in enumerate(records):
        where = f"{run / EVAL_FILE}:{i + 1}"
        fid = str(rec.get("frame_id", ""))
        if fid not in frames:
            frames[fid] = FrameView(fid, find_frame(root, fid))
        estimate = _pose(rec, "_pred", where)
        if estimate is None:
            raise UserError(f"{where}: no R_pred and t_pred; expected a predictions.jsonl line of rfmpose eval")
        category = str(rec.get("category", "?"))
        frames[fid].objects.append(ObjectView(
            i, f"{category} #{rec.get('instance_id', i)}", category, estimate, _pose(rec, "_gt", where),
            rec.get("rot_err_deg"), rec.get("trans_err_cm"), cands.clouds[i], cands.candidates[i],
            is_symmetric(category, bool(rec.get("handle_visible", True))), slot=len(frames[fid].objects)))
    view = RunView("eval", run, f"eval of {metrics.get('method') or ckpt} ({len(records)} objects)",
                   list(frames.values()), summary=eval_summary(metrics), score_kind=cands.info.get("score"),
                   keep_ratio=cands.info.get("keep_ratio"))
    missing = [f.frame_id for f in view.frames if f.prefix is None]
    if missing:
        view.notes.append(f"no depth image for {len(missing)} of {len(view.frames)} frames under data root "
                          f"{root} (e.g. {missing[0]}): only the objects' clouds are shown")
    return view


def json_number(value: Any) -> float:
    """A number of a run's JSON, NaN where the file holds something else."""
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else float("nan")


def eval_summary(metrics: dict[str, Any]) -> list[str]:
    """Markdown lines of an eval run's mean accuracy."""
    mean = (metrics.get("accuracy") or {}).get("mean") or {}
    mean = {k: json_number(v) for k, v in mean.items()} if isinstance(mean, dict) else {}
    keys = [k for k in ("5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm") if k in mean]
    if not keys:
        return []
    cells = " · ".join(f"{k.replace('deg', '°')} **{100 * mean[k]:.1f}**" for k in keys)
    errors = f"mean error {mean.get('rot_err', float('nan')):.1f}° / {mean.get('trans_err', float('nan')):.2f} cm"
    return [f"accuracy (%): {cells}", errors]


def load_predict(output: Path) -> RunView:
    """The JSON of ``rfmpose predict --candidates`` (:func:`load_run`)."""
    poses = read_json(output, "the output of rfmpose predict")
    if not isinstance(poses, list) or not all(isinstance(p, dict) and "R" in p and "t" in p for p in poses):
        raise UserError(f"{output} is not the output of rfmpose predict (a list of objects with R and t)")
    path = candidates_path_of_output(output)
    cands = _candidate_file(path, len(poses),
                            f"{output} has no candidates ({path.name} is missing; predict writes them only when "
                            "asked); re-run rfmpose predict with --candidates")
    frame = FrameView("predict", None)
    for i, rec in enumerate(poses):
        pose = _pose(rec, "", f"{output}: object {i}")
        category = str(rec.get("category", "?"))
        frame.objects.append(ObjectView(int(rec.get("index", i)), f"{category} (object {i})", category, pose,
                                        cloud=cands.clouds[i], candidates=cands.candidates[i],
                                        symmetric=is_symmetric(category), slot=i))
    return RunView("predict", output, f"predict: {output.name} ({len(poses)} objects)", [frame],
                   score_kind=cands.info.get("score"), keep_ratio=cands.info.get("keep_ratio"),
                   frame_points=cands.frame_points)
