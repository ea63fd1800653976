"""A tracking run (``rfmpose track``) read for the viewer: frames, trajectories, events, accuracy.

``track.jsonl`` gives every frame's estimated pose of every instance (and ``lost`` lines);
the sequence folder (``summary.json``'s ``sequence``, else ``config.yaml``'s ``track.seq``) gives
each frame's depth, the instances' clouds and their true poses, read when a frame is shown.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rfmpose.errors import UserError
from rfmpose.viewer.loading import (FrameView, ObjectView, Pose, RunView, TRACK_FILE, is_symmetric, json_number, read_json,
                                    read_jsonl)

#: Points of an instance's cloud kept for display.
MAX_OBJECT_POINTS = 2048


@dataclass
class TrackData:
    """What a tracking run adds to a :class:`~rfmpose.viewer.loading.RunView`.

    Attributes:
        sequence: The sequence folder, or None when it is not on this machine.
        keys: Instance keys, in order of first appearance.
        by_frame: Frame index → its ``track.jsonl`` lines.
        paths: Instance key → ``(frames (n,), positions (n, 3))`` of its estimates (lost frames left out).
        events: ``(frame, key, kind, position)`` with kind ``lost`` (first frame of a gap, at the
            last pose) or ``reinit`` (re-initialised after a gap).
        running: ``(F, 4)``: per frame, the scored instance-frames so far, the fraction of them
            within 5°5cm, their mean rotation error (°) and mean translation error (cm).
        settings: Crop settings of the run (``min_points``, ``min_pixels``).
    """

    sequence: Path | None
    keys: list[str]
    by_frame: dict[int, list[dict[str, Any]]]
    paths: dict[str, tuple[np.ndarray, np.ndarray]]
    events: list[tuple[int, str, str, np.ndarray]]
    running: np.ndarray
    settings: dict[str, int] = field(default_factory=dict)
    loaded: set[int] = field(default_factory=set)

    def failures(self, max_rot_err: float, max_trans_err: float) -> list[dict[str, Any]]:
        """Scored lines over either threshold, worst first (by the larger of the two errors
        relative to its threshold)."""
        lines = [r for rs in self.by_frame.values() for r in rs
                 if r.get("rot_err") is not None and (r["rot_err"] > max_rot_err or r["trans_err"] > max_trans_err)]
        return sorted(lines, key=lambda r: -max(r["rot_err"] / max_rot_err, r["trans_err"] / max_trans_err))


def _sequence(run: Path, summary: dict[str, Any]) -> Path | None:
    seq = summary.get("sequence")
    if not seq and (run / "config.yaml").is_file():
        import yaml

        cfg = yaml.safe_load((run / "config.yaml").read_text(encoding="utf-8")) or {}
        seq = (cfg.get("track") or {}).get("seq")
    if not seq:
        return None
    path = Path(str(seq)).expanduser()
    return path if path.is_dir() else None


def _settings(run: Path) -> dict[str, int]:
    out = {"min_points": 50, "min_pixels": 50}
    if (run / "config.yaml").is_file():
        import yaml

        cfg = yaml.safe_load((run / "config.yaml").read_text(encoding="utf-8")) or {}
        track = cfg.get("track") or {}
        out.update({k: int(track[k]) for k in out if track.get(k) is not None})
    return out


def _running(by_frame: dict[int, list[dict[str, Any]]], frames: int) -> np.ndarray:
    out = np.full((frames, 4), np.nan)
    rot, trans = [], []
    for f in range(frames):
        for r in by_frame.get(f, []):
            if r.get("scored") and r.get("rot_err") is not None:
                rot.append(float(r["rot_err"]))
                trans.append(float(r["trans_err"]))
        if rot:
            r_arr, t_arr = np.asarray(rot), np.asarray(trans)
            out[f] = (len(rot), np.mean((r_arr <= 5.0) & (t_arr <= 5.0)), r_arr.mean(), t_arr.mean())
        else:
            out[f, 0] = 0
    return out


def _paths_and_events(lines: list[dict[str, Any]]) -> tuple[dict, list]:
    paths: dict[str, list[tuple[int, np.ndarray]]] = {}
    events = []
    lost: set[str] = set()
    for r in lines:
        key, t = str(r["instance"]), np.asarray(r["t"], np.float64)
        if r.get("status") == "lost":
            if key not in lost:
                events.append((int(r["frame"]), key, "lost", t))
            lost.add(key)
            continue
        lost.discard(key)
        if r.get("reinit"):
            events.append((int(r["frame"]), key, "reinit", t))
        paths.setdefault(key, []).append((int(r["frame"]), t))
    arrays = {k: (np.array([f for f, _ in v]), np.stack([t for _, t in v])) for k, v in paths.items()}
    return arrays, events


def load_track(run: Path) -> RunView:
    """An ``rfmpose track`` run folder (:func:`rfmpose.viewer.runs.load_run`)."""
    lines = read_jsonl(run / TRACK_FILE)
    for n, r in enumerate(lines, 1):
        if not all(k in r for k in ("frame", "frame_id", "instance", "R", "t")):
            raise UserError(f"{run / TRACK_FILE}:{n}: expected a track.jsonl line of rfmpose track "
                            "(frame, frame_id, instance, R, t)")
    if not lines:
        raise UserError(f"{run / TRACK_FILE} is empty: the tracking run wrote no frame")
    summary = read_json(run / "summary.json", "the summary.json of rfmpose track") \
        if (run / "summary.json").is_file() else {}
    by_frame: dict[int, list[dict[str, Any]]] = {}
    for r in lines:
        by_frame.setdefault(int(r["frame"]), []).append(r)
    count = max(by_frame) + 1
    seq = _sequence(run, summary)
    frame_ids = {f: str(rs[0]["frame_id"]) for f, rs in by_frame.items()}
    frames = [FrameView(frame_ids.get(f, f"frame {f}"), _prefix(seq, frame_ids.get(f))) for f in range(count)]
    keys = list(dict.fromkeys(str(r["instance"]) for r in lines))
    paths, events = _paths_and_events(lines)
    track = TrackData(seq, keys, by_frame, paths, events, _running(by_frame, count), _settings(run))
    view = RunView("track", run, f"track of {Path(str(summary.get('sequence', run))).name} ({count} frames, "
                   f"{len(keys)} instances, {summary.get('model') or 'model'})", frames,
                   summary=_track_summary(summary), track=track)
    if seq is None:
        view.notes.append(f"sequence folder {summary.get('sequence') or '(not recorded)'} is not on this "
                          "machine: no depth, clouds or true boxes, only the estimates")
    return view


def _prefix(seq: Path | None, frame_id: str | None) -> Path | None:
    if seq is None or not frame_id:
        return None
    prefix = seq / frame_id.rsplit("/", 1)[-1]
    return prefix if Path(f"{prefix}_depth.png").is_file() else None


def _track_summary(summary: dict[str, Any]) -> list[str]:
    mean = (summary.get("metrics") or {}).get("mean")
    if not mean or not isinstance(mean, dict):
        return []
    mean = {k: json_number(mean.get(k)) for k in ("5deg5cm", "rot_err", "trans_err")}
    return [f"whole run (mean over categories): 5°5cm **{100 * mean['5deg5cm']:.1f} %**, "
            f"{mean['rot_err']:.1f}° / {mean['trans_err']:.2f} cm"]


def frame_objects(view: RunView, index: int) -> list[ObjectView]:
    """The objects of frame ``index`` of a tracking run, with their clouds and true poses read
    from the sequence (once), and the lost instances at their last pose."""
    track: TrackData = view.track
    frame = view.frames[index]
    if index in track.loaded:
        return frame.objects
    crops = _crops(frame.prefix, track.settings) if frame.prefix is not None else {}
    objects = []
    for r in track.by_frame.get(index, []):
        category, key = str(r.get("category", "?")), str(r["instance"])
        crop = crops.get(r.get("instance_id"))
        truth = Pose(crop["R"], crop["t"], crop["size"]) if crop is not None else None
        cloud = crop["points"] if crop is not None else None
        handle = bool(crop["handle_visible"]) if crop is not None else True
        size = np.asarray(r["size"], np.float64) if r.get("size") is not None else None
        objects.append(ObjectView(track.keys.index(key), key, category,
                                  Pose(np.asarray(r["R"], np.float64), np.asarray(r["t"], np.float64), size),
                                  truth, r.get("rot_err") if r.get("scored") else None,
                                  r.get("trans_err") if r.get("scored") else None, cloud,
                                  symmetric=is_symmetric(category, handle), status=str(r.get("status")),
                                  reinit=bool(r.get("reinit")), slot=track.keys.index(key)))
    frame.objects = objects
    track.loaded.add(index)
    return objects


def _crops(prefix: Path, settings: dict[str, int]) -> dict[int, dict[str, Any]]:
    """The frame's instance crops by instance id (clouds subsampled for display)."""
    from rfmpose.data.crops import crop_frame
    from rfmpose.data.frames import detect_kind

    crops, _ = crop_frame(prefix, detect_kind(prefix.parent.parent), settings["min_points"], None, None,
                          settings["min_pixels"])
    out = {}
    for c in crops:
        points = c["points"]
        step = max(1, int(np.ceil(len(points) / MAX_OBJECT_POINTS)))
        out[int(c["instance_id"])] = {**c, "points": points[::step]}
    return out
