"""The network side of tracking: a frame dataset and a thin LightningModule around the model.

One code path: :class:`TrackingModule` wraps the *same* :class:`~rfmpose.models.pose_model.PoseModel`
that ``rfmpose eval`` uses and calls only :meth:`~rfmpose.models.pose_model.PoseModel.estimate`:

- a tracked instance: the flow warm-started from the previous pose, ``estimate(batch,
  settings.tracked, x_init=encode_pose(seed), t0=t0)`` (K and H' of a tracked frame), ranked and
  aggregated as configured (a stage-2 model's
  critic scores the candidates at ``s_{H'−1}``, as for single frames);
- ``track.init=detect`` (first appearance / re-appearance): the full single-frame estimate;
- ``track.init=gt_noise``: no network, the seed (perturbed ground truth) is the pose.

The per-instance state (previous pose, lost/seen) lives in
:class:`rfmpose.tracking.callback.TrackingCallback`, which writes the frame's plan into the batch
in ``on_predict_batch_start`` (key ``"track"``) and reads the poses back in
``on_predict_batch_end``; the wrapper itself is stateless apart from its random generator.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
import dataclasses
from dataclasses import dataclass, field
from typing import Any

import lightning as L
import torch
from torch import Tensor
from torch.utils.data import Dataset

from rfmpose.inference.pipeline import build_component, build_ranker
from rfmpose.inference.settings import InferenceSettings

#: Per-instance modes of a frame's plan.
TRACK, GT_NOISE, DETECT = "track", "gt_noise", "detect"
INIT_MODES = (GT_NOISE, DETECT)


@dataclass
class TrackSettings:
    """Sampling settings of tracking.

    Attributes:
        init: ``gt_noise`` or ``detect``: how an instance starts (and restarts after a gap).
        start_time: t0 of the warm-started flow.
        num_candidates: K of a tracked frame.
        steps: H' of a tracked frame (integration steps from t0 to 1).
        detect: The :class:`~rfmpose.inference.settings.InferenceSettings` of full single-frame
            estimates (``init=detect``: K, H), and of every estimate's ranker, ρ, aggregator and
            refinement passes, tracked or detected (or a mapping of its fields).
        rot_noise_deg: CAPTRA rotation perturbation: |N(0,1)|·this, random axis.
        trans_noise_cm: CAPTRA translation perturbation: N(0,1)·this, random direction.
        seed: Seed of the perturbations and the prior draws.
        reinit_confidence: With ``init=detect`` and a calibrated model: a tracked instance whose
            last confidence is below this is detected afresh (None: never for its confidence).
        num_points: Points of a tracked instance: the first this many of the frame's sample (a
            random subset; None: all of them). Detections use them all. The encoder's cost is
            proportional to it.
        turns: Of a tracked mug's K candidates, this many start from its previous pose turned
            about its axis (by 360°/(turns + 1) steps), so that a handle that comes into view on
            another side than the track's can win the ranking (0: none). A late ``start_time``
            keeps a track steady; these candidates let it still find a handle that reappears.
            At most K − 1 of them.
        motion: How a tracked instance's previous pose is carried to this frame before the
            flow refines it: ``centroid`` (its rotation kept, re-centred on the new centroid)
            or ``icp`` (moved by the ICP motion of its observed cloud,
            :func:`rfmpose.tracking.motion.register`).
        smoothing: The weight of a tracked frame's estimate against the carried pose, in (0, 1]
            (:func:`rfmpose.tracking.motion.smooth`; 1: the estimate as it is). Below 1 it
            averages the estimates over frames; use it with ``motion=icp``, whose carried pose
            moves with the object.
    """

    init: str = GT_NOISE
    start_time: float = 0.9
    num_candidates: int = 10
    steps: int = 2
    detect: Any = field(default_factory=InferenceSettings)
    rot_noise_deg: float = 5.0
    trans_noise_cm: float = 3.0
    seed: int = 0
    reinit_confidence: float | None = 0.3
    num_points: int | None = None
    turns: int = 3
    motion: str = "icp"
    smoothing: float = 0.3

    def __post_init__(self) -> None:
        if self.init not in INIT_MODES:
            raise ValueError(f"track.init must be one of {', '.join(INIT_MODES)}, got {self.init!r}")
        if not 0.0 <= float(self.start_time) < 1.0:
            raise ValueError(f"track.start_time must be in [0, 1), got {self.start_time}")
        if int(self.num_candidates) < 1 or int(self.steps) < 1:
            raise ValueError("track.num_candidates and track.steps must be >= 1")
        self.detect = InferenceSettings.of(self.detect)
        if self.num_points is not None and (isinstance(self.num_points, bool) or int(self.num_points) < 16):
            raise ValueError(f"track.num_points must be an integer >= 16 or null, got {self.num_points!r}")
        from rfmpose.tracking.motion import MOTIONS

        if self.motion not in MOTIONS:
            raise ValueError(f"track.motion must be one of {', '.join(MOTIONS)}, got {self.motion!r}")
        if not 0.0 < float(self.smoothing) <= 1.0:
            raise ValueError(f"track.smoothing must be in (0, 1], got {self.smoothing}")
        if isinstance(self.turns, bool) or int(self.turns) < 0:
            raise ValueError(f"track.turns must be an integer >= 0, got {self.turns!r}")
        if self.reinit_confidence is not None and not 0.0 <= float(self.reinit_confidence) <= 1.0:
            raise ValueError(f"track.reinit_confidence must be in [0, 1] or null, got {self.reinit_confidence}")

    @property
    def tracked(self) -> InferenceSettings:
        """The settings of a tracked frame: :attr:`detect`'s with this K and H' (the points are
        filtered before the seed is encoded, so the estimate filters them no more)."""
        return self.detect.replace(num_candidates=int(self.num_candidates), steps=int(self.steps), cloud_filter="none")

    def as_dict(self) -> dict[str, Any]:
        """Plain data (``summary.json``)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {**out, "detect": self.detect.as_dict()}


def turned_seeds(R: Tensor, t: Tensor, category: Tensor, k: int, turns: int) -> tuple[Tensor, Tensor]:
    """Per-candidate seeds ``(B, K, 3, 3)``, ``(B, K, 3)``: each instance's pose K times, the last
    ``turns`` of a mug's turned about its own y axis by ``j·360°/(turns + 1)``, ``j = 1..turns``."""
    from rfmpose.categories import CATEGORIES
    from rfmpose.geometry.rotations import rotation_about_y

    R_k, t_k = R[:, None].repeat(1, k, 1, 1), t[:, None].repeat(1, k, 1)
    angles = torch.arange(1, turns + 1, dtype=R.dtype, device=R.device) * (2 * torch.pi / (turns + 1))
    turn = rotation_about_y(angles)
    mugs = torch.as_tensor(category).reshape(-1).to(R.device) == CATEGORIES.index("mug")
    R_k[mugs, k - turns:] = R[mugs][:, None] @ turn
    return R_k, t_k


def collate_frame(frame: Any) -> dict[str, Any]:
    """The batch of one :class:`~rfmpose.data.sequences.SequenceFrame`: its instances' samples
    collated (contract dicts), plus ``keys`` (instance keys), ``frame_index``, ``frame_id``."""
    keys = list(frame.samples)
    if keys:
        batch = torch.utils.data.default_collate([frame.samples[k] for k in keys])
    else:
        batch = {"points": torch.zeros(0, 0, 3)}
    batch["keys"] = keys
    batch["frame_index"] = int(frame.index)
    batch["frame_id"] = str(frame.frame_id)
    return batch


class FrameDataset(Dataset):
    """Frames of a sequence as batches (one frame = one batch), in order, with data timing.

    Args:
        frames: A :class:`~rfmpose.data.sequences.FrameSource` or any indexable sequence of
            ``SequenceFrame``.

    Each item is :func:`collate_frame` of the frame plus ``data_time`` (seconds spent reading,
    cropping, sampling and collating it). Use with ``DataLoader(batch_size=None)``.
    """

    def __init__(self, frames: Sequence[Any]) -> None:
        self.frames = frames

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, Any]:
        start = time.perf_counter()
        batch = collate_frame(self.frames[index])
        batch["data_time"] = time.perf_counter() - start
        return batch


def _sub(batch: Mapping[str, Any], idx: list[int], n: int) -> dict[str, Any]:
    """Rows ``idx`` of the per-instance entries of a frame batch."""
    out: dict[str, Any] = {}
    index = torch.as_tensor(idx, dtype=torch.long)
    for key, value in batch.items():
        if isinstance(value, Tensor) and value.dim() > 0 and value.shape[0] == n:
            out[key] = value[index.to(value.device)]
        elif isinstance(value, list) and len(value) == n:
            out[key] = [value[i] for i in idx]
    return out


class TrackingModule(L.LightningModule):
    """``predict_step`` of one frame for a trained model (see the module docstring).

    Args:
        model: The :class:`~rfmpose.models.pose_model.PoseModel`.
        settings: :class:`TrackSettings` (its ``detect`` settings name the ranker and aggregator).
        networks: The runner of the model's networks (an inference backend's,
            :mod:`rfmpose.inference.backends`); None: the model's modules in torch.
    """

    def __init__(self, model: Any, settings: TrackSettings, networks: Any = None) -> None:
        super().__init__()
        self.model = model
        self.settings = settings
        d = settings.detect
        components = {"ranker": build_ranker(d.ranker, purpose="tracking"),
                      "aggregator": build_component("aggregator", d.aggregator)}
        self.detect_settings = d.replace(**components)  # built once, not per frame
        self.track_settings = settings.tracked.replace(**components)
        self.generator = torch.Generator().manual_seed(int(settings.seed) + 1)
        self.networks = networks

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def _estimate(self, batch: Mapping[str, Any], settings: InferenceSettings, **start: Any) -> tuple:
        out = self.model.estimate(batch, settings, generator=self.generator, networks=self.networks, **start)
        return out["R"], out["t"], out.get("size"), out.get("confidence")

    @torch.no_grad()
    def track(self, batch: Mapping[str, Any], seed_R: Tensor, seed_t: Tensor) -> tuple:
        """Poses of tracked instances from their seeds ``(B, 3, 3)``, ``(B, 3)`` (already
        re-centred on this frame's centroids): the warm-started flow, ranked and aggregated.

        Returns:
            ``(R (B, 3, 3), t (B, 3), size (B, 3) or None without a size head, confidence (B,)
            or None without a calibration)``.
        """
        s = self.settings
        points = batch["points"].to(self.device)
        if s.num_points is not None:
            points = points[:, :int(s.num_points)]
        # filtered first, so that the seed is encoded about the centroid the flow decodes with
        points = self.model.observe(points, s.detect.cloud_filter)[0]
        seed_R, seed_t = seed_R.to(points), seed_t.to(points)
        turns = min(int(s.turns), int(s.num_candidates) - 1)
        if turns:
            seed_R, seed_t = turned_seeds(seed_R, seed_t, batch["category"], int(s.num_candidates), turns)
        x_init = self.model.encode_pose(seed_R, seed_t, points)
        return self._estimate({**batch, "points": points}, self.track_settings, x_init=x_init, t0=float(s.start_time))

    @torch.no_grad()
    def detect(self, batch: Mapping[str, Any]) -> tuple:
        """Full single-frame estimates, as ``rfmpose eval`` runs them: ``(R, t, size, confidence)``
        (None where the model has no size head or calibration)."""
        return self._estimate(batch, self.detect_settings)

    def predict_step(self, batch: Mapping[str, Any], batch_idx: int = 0) -> dict[str, Any]:
        """Poses of a frame's instances following ``batch["track"]`` (the callback's plan:
        ``mode`` per instance, ``seed_R (B,3,3)``, ``seed_t (B,3)``).

        Returns ``{"R": (B,3,3), "t": (B,3), "net_time": seconds, "ran_network": bool}`` on the
        CPU, plus ``"size" (B,3)`` with a size head and ``"confidence" (B,)`` with a calibrated
        model (NaN for instances not run this frame).
        """
        plan = batch["track"]
        modes: list[str] = plan["mode"]
        n = len(modes)
        R = plan["seed_R"].detach().to("cpu", torch.float32).clone()
        t = plan["seed_t"].detach().to("cpu", torch.float32).clone()
        tracked = [i for i, m in enumerate(modes) if m == TRACK]
        detected = [i for i, m in enumerate(modes) if m == DETECT]
        size = torch.full((n, 3), float("nan")) if self.model.size is not None else None
        confidence = torch.full((n,), float("nan")) if getattr(self.model, "confidence", None) is not None else None
        self._sync()
        start = time.perf_counter()
        results = []
        if tracked:
            results.append((tracked, self.track(_sub(batch, tracked, n), plan["seed_R"][tracked].to(self.device),
                                                plan["seed_t"][tracked].to(self.device))))
        if detected:
            results.append((detected, self.detect(_sub(batch, detected, n))))
        for rows, (r, tt, sz, conf) in results:
            R[rows], t[rows] = r.float().cpu(), tt.float().cpu()
            if size is not None and sz is not None:
                size[rows] = sz.float().cpu()
            if confidence is not None and conf is not None:
                confidence[rows] = conf.float().cpu()
        self._sync()
        elapsed = time.perf_counter() - start
        out = {"R": R, "t": t, "net_time": elapsed, "ran_network": bool(tracked or detected)}
        if size is not None:
            out["size"] = size
        if confidence is not None:
            out["confidence"] = confidence
        return out
