"""The streaming tracker: poses from a sensor's frames, fed one at a time.

::

    from rfmpose import Tracker

    tracker = Tracker.from_checkpoint()                      # the bundled model
    for depth, instance_map, K in camera_frames():           # your sensor and segmenter
        objects = tracker.update(depth, instance_map, {1: "mug", 2: "bowl"}, K, depth_unit="mm")
        for obj in objects.values():
            print(obj.instance_id, obj.state, obj.confidence, obj.R, obj.t)

The tracker keeps one state per instance id (:class:`~rfmpose.tracking.state.TrackState`, the
same rules as ``rfmpose track``): a new instance is estimated by the full single-frame
estimator, a tracked one from its previous pose (K and H' of a tracked frame), and an instance is
detected afresh when it reappears after frames without enough points, or (a calibrated model,
``reinit_confidence``) when its confidence falls. The networks are those of
:class:`~rfmpose.tracking.module.TrackingModule`, called directly (no Lightning loop).
docs/tracking.md, "Streaming API", has the camera loop.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from rfmpose.api import MAX_DISTANCE_M, MIN_DISTANCE_M, InputError, validate_category
from rfmpose.categories import CATEGORIES
from rfmpose.tracking.module import DETECT, TrackingModule, TrackSettings, collate_frame
from rfmpose.tracking.state import LOST, TrackState

#: Metres per depth unit of :meth:`Tracker.update`'s ``depth_unit`` names.
DEPTH_UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2}


@dataclass(frozen=True)
class TrackedObject:
    """One instance's estimate in a frame.

    Attributes:
        instance_id: The id of its mask.
        category: Its category name.
        R: Rotation ``(3, 3)``, object to camera.
        t: Translation ``(3,)``, metres, camera frame.
        size: Box sides ``(3,)`` in metres (None for a model without a size head).
        confidence: Estimated probability that the pose is within 5° and 5 cm (None for an
            uncalibrated model); docs/evaluation.md, "Confidence".
        state: ``new`` (first estimate), ``tracked`` (from the previous pose), ``reinitialised``
            (detected afresh) or ``lost`` (not in this frame or too few points: its last pose).
        frame: The frame's index in the stream.
        timestamp: The frame's timestamp, as given (None if none was).
    """

    instance_id: int
    category: str
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray | None
    confidence: float | None
    state: str
    frame: int
    timestamp: float | None = None


def _depth_metres_per_unit(depth_unit: Any) -> float:
    if isinstance(depth_unit, str):
        if depth_unit not in DEPTH_UNITS:
            raise InputError(f"depth_unit {depth_unit!r}: expected one of {', '.join(DEPTH_UNITS)} or a number "
                             "of metres per depth unit (e.g. 0.001 for millimetres, RealSense's depth_scale)")
        return DEPTH_UNITS[depth_unit]
    try:
        scale = float(depth_unit)
    except (TypeError, ValueError):
        raise InputError(f"depth_unit {depth_unit!r}: expected m, mm, cm or metres per unit (a number)") from None
    if not 0 < scale < 100:
        raise InputError(f"depth_unit {depth_unit!r}: metres per depth unit must be positive and below 100")
    return scale


def _intrinsics(value: Any) -> Any:
    """An :class:`~rfmpose.data.camera.Intrinsics` from one, ``"fx,fy,cx,cy"``, a file, four
    numbers or a 3×3 matrix."""
    from rfmpose.data.camera import Intrinsics, parse_intrinsics
    from rfmpose.errors import UserError

    if isinstance(value, Intrinsics):
        return value
    if isinstance(value, str):
        try:
            return parse_intrinsics(value)
        except UserError as exc:
            raise InputError(str(exc)) from None
    arr = np.asarray(value, dtype=float)
    if arr.shape == (3, 3):
        arr = np.array([arr[0, 0], arr[1, 1], arr[0, 2], arr[1, 2]])
    if arr.shape != (4,) or not np.isfinite(arr).all() or arr[0] <= 0 or arr[1] <= 0:
        raise InputError(f"intrinsics {value!r}: expected fx,fy,cx,cy (fx, fy > 0), a 3x3 matrix or an Intrinsics")
    return Intrinsics(*map(float, arr))


class Tracker:
    """Track every instance of a stream of depth frames and instance masks.

    Args:
        estimator: A :class:`~rfmpose.api.PoseEstimator` (its model, networks, inference
            settings and point count).
        settings: :class:`~rfmpose.tracking.module.TrackSettings` of the tracked frames (or a
            mapping of some of its fields); None: the defaults with ``init="detect"``. Their
            ``detect`` settings are replaced by the estimator's.
        min_pixels: An instance with fewer mask pixels counts as absent in a frame.
        min_points: ... and with fewer valid depth points.
    """

    def __init__(self, estimator: Any, settings: Any = None, min_pixels: int = 50, min_points: int = 50) -> None:
        import dataclasses

        if isinstance(settings, TrackSettings):
            settings = dataclasses.asdict(settings) | {"detect": settings.detect}
        fields = {"init": DETECT, **dict(settings or {})}
        if fields["init"] != DETECT:
            raise InputError(f"Tracker: init={fields['init']!r}; a stream has no ground truth to start from, "
                             "use init='detect'")
        fields["detect"] = estimator.settings
        fields.setdefault("seed", estimator.seed)
        self.estimator = estimator
        self.settings = TrackSettings(**fields)
        self.min_pixels, self.min_points = int(min_pixels), int(min_points)
        self.module = TrackingModule(estimator.model, self.settings, networks=estimator.networks)
        self.module.eval()
        self.state = TrackState(self.settings)
        self.frames = 0
        self.network_seconds = 0.0

    @classmethod
    def from_checkpoint(cls, path: Any = None, settings: Any = None, inference: Any = None, device: Any = "cpu",
                        seed: int = 0) -> "Tracker":
        """A tracker of a checkpoint or model name (None: the bundled model).

        Args:
            path: As :meth:`rfmpose.api.PoseEstimator.from_checkpoint`.
            settings: The tracking settings (:class:`TrackSettings` or a mapping of its fields).
            inference: The single-frame estimates' settings (an
                :class:`~rfmpose.inference.settings.InferenceSettings` or a mapping).
            device: Torch device.
            seed: Seed of resampling and sampling.
        """
        from rfmpose.api import PoseEstimator

        return cls(PoseEstimator.from_checkpoint(path, inference, device=device, seed=seed), settings)

    def reset(self) -> None:
        """Forget every instance (a new scene)."""
        self.state.reset()
        self.frames = 0
        self.network_seconds = 0.0

    @property
    def fps(self) -> float:
        """Frames per second of the networks so far (NaN before the first frame)."""
        return self.frames / self.network_seconds if self.network_seconds > 0 else float("nan")

    def _samples(self, depth: Any, masks: Any, categories: Mapping[int, str], intrinsics: Any,
                 depth_unit: Any) -> dict[str, dict[str, Any]]:
        from rfmpose.data.crops import mask_crops
        from rfmpose.data.sequences import crop_sample

        metres = _depth_metres_per_unit(depth_unit)
        depth = np.asarray(depth)
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number):
            raise InputError(f"depth: expected an (H, W) array of numbers, got {depth.dtype} of shape {depth.shape}")
        depth_mm = np.nan_to_num(depth.astype(np.float64) * (metres * 1000.0), nan=0.0, posinf=0.0, neginf=0.0)
        depth_mm[depth_mm < 0] = 0.0
        if not isinstance(masks, Mapping):
            masks = np.asarray(masks)
            if masks.shape != depth.shape:
                raise InputError(f"masks: an instance map of shape {masks.shape}, but the depth is {depth.shape}")
        else:
            for inst, m in masks.items():
                if np.shape(m) != depth.shape:
                    raise InputError(f"masks[{inst}]: shape {np.shape(m)}, but the depth is {depth.shape}")
        instances = []
        for inst, name in categories.items():
            try:
                index = validate_category(name)
            except InputError as exc:
                raise InputError(f"categories[{inst}]: {exc}") from None
            instances.append((int(inst), index, CATEGORIES[index]))
        intr = _intrinsics(intrinsics)
        fid = f"stream/{self.frames:06d}"
        crops, _ = mask_crops(depth_mm, masks, instances, intr, fid, self.min_points, self.min_pixels)
        for c in crops:
            distance = float(np.median(c["points"][:, 2]))
            if not MIN_DISTANCE_M <= distance <= MAX_DISTANCE_M:
                raise InputError(f"instance {int(c['instance_id'])}: its points are {distance:.3g} m away (median) "
                                 f"with depth_unit={depth_unit!r}; expected {MIN_DISTANCE_M:g} to {MAX_DISTANCE_M:g} m: "
                                 "check the depth's unit")
        return {str(int(c["instance_id"])): crop_sample(c, self.estimator.num_points, self.estimator.seed, self.frames)
                for c in crops}

    def update(self, depth: Any, masks: Any, categories: Mapping[int, str], intrinsics: Any,
               depth_unit: Any = "mm", timestamp: float | None = None) -> dict[int, TrackedObject]:
        """The poses of a frame's instances.

        Args:
            depth: Depth image ``(H, W)`` (0, NaN or negative: no measurement).
            masks: The segmenter's instance-id map ``(H, W)`` (ids not in ``categories`` are
                ignored), or a mapping of instance id → boolean mask ``(H, W)``.
            categories: Instance id → category name, for the instances to track.
            intrinsics: This frame's camera: ``fx,fy,cx,cy`` (a string or four numbers), a 3×3
                matrix or an :class:`~rfmpose.data.camera.Intrinsics`; it may change per frame.
            depth_unit: ``mm`` (a 16-bit depth image), ``m``, ``cm`` or metres per unit (a number).
            timestamp: Kept in the results, as given.

        Returns:
            Instance id → :class:`TrackedObject`, for every instance seen so far (those absent
            or with too few points this frame: ``state="lost"`` and their last pose).

        Raises:
            InputError: A depth or mask of the wrong shape, an unknown category, bad
                intrinsics, or points outside 5 cm to 10 m (a wrong ``depth_unit``). The state
                is unchanged then.
        """
        samples = self._samples(depth, masks, categories, intrinsics, depth_unit)
        from rfmpose.data.sequences import SequenceFrame

        batch = collate_frame(SequenceFrame(self.frames, f"stream/{self.frames:06d}", samples))
        batch["points"] = batch["points"].to(self.module.model.device) if samples else batch["points"]
        plan = self.state.plan(batch)
        batch["track"] = plan
        with torch.no_grad():
            outputs = self.module.predict_step(batch)
        records = self.state.update(plan, outputs, batch, {})
        self.frames += 1
        self.network_seconds += float(outputs["net_time"])
        return {int(rec["instance"]): TrackedObject(
            instance_id=int(rec["instance"]), category=rec["category"], R=np.asarray(rec["R"], np.float64),
            t=np.asarray(rec["t"], np.float64), size=np.asarray(rec["size"], np.float64) if "size" in rec else None,
            confidence=rec.get("confidence") if rec["state"] != LOST else None, state=rec["state"],
            frame=int(rec["frame"]), timestamp=timestamp) for rec in records}

