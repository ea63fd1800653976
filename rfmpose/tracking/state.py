"""The per-instance state of tracking, one implementation for ``rfmpose track`` and the streaming
:class:`~rfmpose.tracking.tracker.Tracker`.

:class:`TrackState` plans a frame and takes its poses back:

- :meth:`TrackState.plan`: an instance with a live state is *tracked* from its previous pose,
  carried to this frame: by the motion of its cloud with ``track.motion=icp``
  (:func:`rfmpose.tracking.motion.register`), or re-centred on the new observed centroid
  (``t_seed = t_prev − c_prev + c_new``, the rotation kept: the same pose vector relative to
  the cloud); an instance seen for the first time, back after frames without enough points, or
  (``track.reinit_confidence``, with ``init=detect`` and a calibrated model) whose last
  confidence fell below the threshold is (re-)initialised from ``track.init``: ``gt_noise``
  (CAPTRA: the frame's ground truth rotated by |N(0,1)|·5° about a random axis and shifted by
  N(0,1)·3 cm in a random direction, seeded) or ``detect`` (a full single-frame estimate);
- :meth:`TrackState.update`: stores the poses as the new state (with ``track.smoothing`` below
  1, a tracked instance's estimate averaged with its carried pose,
  :func:`rfmpose.tracking.motion.smooth`) and returns one record per instance (the lines of
  ``track.jsonl``); an instance absent from the frame keeps its last pose and gets a ``"lost"``
  record.

Records with ``"scored": true`` enter the metrics: tracked frames and ``detect`` initialisations
(predictions); ``gt_noise`` initialisations are given, not predicted, and are not scored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rfmpose.categories import CATEGORIES, SYMMETRIC_CATEGORIES
from rfmpose.errors import UserError
from rfmpose.geometry.rotations import perturb_rotation
from rfmpose.metrics.errors import pose_errors
from rfmpose.tracking.module import DETECT, GT_NOISE, TRACK, TrackSettings

#: What a record's instance went through this frame (``state`` of a record).
NEW, TRACKED, REINITIALISED, LOST = "new", "tracked", "reinitialised", "lost"


@dataclass
class InstanceState:
    """What is kept of an instance between frames.

    Attributes:
        R: Last pose's rotation ``(3, 3)``.
        t: Last pose's translation ``(3,)``.
        centroid: Observed centroid of the frame that pose belongs to ``(3,)``.
        category: Category index.
        last_frame: Index of the frame of the last pose.
        lost: True while the instance has too few points (re-initialised when it returns).
        confidence: The last pose's confidence (None: the model is not calibrated).
        points: The observed cloud of that frame ``(N, 3)`` (kept for ``track.motion=icp``).
        far: Whether that frame's estimate was far from the carried pose (``track.smoothing``).
    """

    R: Tensor
    t: Tensor
    centroid: Tensor
    category: int
    last_frame: int
    lost: bool = False
    confidence: float | None = None
    points: np.ndarray | None = None
    far: bool = False


def perturb_pose(R: Tensor, t: Tensor, rot_deg: float, trans_cm: float,
                 generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """CAPTRA's initial pose: ``R`` rotated by |N(0,1)|·rot_deg about a random axis, ``t``
    moved by N(0,1)·trans_cm in a uniformly random direction (batched ``(B,3,3)``, ``(B,3)``)."""
    R = R.detach().cpu().float()
    t = t.detach().cpu().float()
    R_noisy = perturb_rotation(R, rot_deg, generator=generator)
    direction = torch.randn(t.shape, generator=generator)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    magnitude = torch.randn(t.shape[:-1] + (1,), generator=generator) * (trans_cm / 100.0)
    return R_noisy, t + magnitude * direction


def _floats(x: Tensor, digits: int = 7) -> Any:
    return [[round(float(v), digits) for v in row] for row in x.tolist()] if x.dim() == 2 \
        else [round(float(v), digits) for v in x.tolist()]


class TrackState:
    """Instance key → :class:`InstanceState`, and the rules that plan a frame and update it.

    Args:
        settings: The :class:`~rfmpose.tracking.module.TrackSettings` (init mode, perturbation,
            seed, re-initialisation threshold).
    """

    def __init__(self, settings: TrackSettings) -> None:
        self.settings = settings
        self.reset()

    def reset(self) -> None:
        """Forget every instance; restart the perturbations' random stream."""
        self.states: dict[str, InstanceState] = {}
        self.generator = torch.Generator().manual_seed(int(self.settings.seed))

    def _doubted(self, state: InstanceState) -> bool:
        """Whether a live instance's last confidence calls for a fresh detection."""
        threshold = self.settings.reinit_confidence
        return (threshold is not None and self.settings.init == DETECT and state.confidence is not None
                and state.confidence < threshold)

    def _carried(self, state: InstanceState, points: Tensor, centroid: Tensor) -> tuple[Tensor, Tensor]:
        """A tracked instance's seed: its previous pose moved as its cloud moved."""
        if self.settings.motion == "icp" and state.points is not None:
            from rfmpose.tracking.motion import register

            R_m, t_m = register(state.points, points.detach().cpu().numpy())
            R_m, t_m = torch.as_tensor(R_m, dtype=torch.float32), torch.as_tensor(t_m, dtype=torch.float32)
            return R_m @ state.R, R_m @ state.t + t_m
        return state.R, state.t - state.centroid + centroid

    def plan(self, batch: dict[str, Any]) -> dict[str, Any]:
        """What to do with each instance of a frame batch (``mode``: track, gt_noise or detect),
        its seed pose (``seed_R``, ``seed_t``) and whether it restarts (``reinit``)."""
        keys: list[str] = batch["keys"]
        n = len(keys)
        modes: list[str] = []
        seed_R = torch.eye(3).repeat(n, 1, 1)
        seed_t = torch.zeros(n, 3)
        reinit = [False] * n
        if n:
            centroids = batch["points"].detach().float().mean(1).cpu()
        noise_rows = []
        for i, key in enumerate(keys):
            state = self.states.get(key)
            if state is not None and not state.lost and not self._doubted(state):
                modes.append(TRACK)
                seed_R[i], seed_t[i] = self._carried(state, batch["points"][i], centroids[i])
                continue
            reinit[i] = state is not None
            modes.append(self.settings.init)
            if self.settings.init == GT_NOISE:
                if "R" not in batch or "t" not in batch:
                    raise UserError(f"track.init=gt_noise needs ground truth (R, t) in frame "
                                    f"{batch.get('frame_id')}; use track.init=detect")
                noise_rows.append(i)
        if noise_rows:
            R_n, t_n = perturb_pose(batch["R"][noise_rows], batch["t"][noise_rows],
                                    self.settings.rot_noise_deg, self.settings.trans_noise_cm,
                                    self.generator)
            seed_R[noise_rows], seed_t[noise_rows] = R_n, t_n
        return {"mode": modes, "seed_R": seed_R, "seed_t": seed_t, "reinit": reinit}

    def _smoothed(self, plan: dict[str, Any], outputs: dict[str, Any], batch: dict[str, Any]) -> tuple:
        """The frame's poses with ``track.smoothing`` below 1: a tracked instance's estimate
        averaged with its carried pose; one far from it (:func:`~rfmpose.tracking.motion.smooth`)
        is held off for a frame (the carried rotation kept) and taken when the next frame's is
        far too. Returns ``(R, t, far)``, ``far`` per instance (False where not tracked)."""
        R, t = outputs["R"], outputs["t"]
        far = [False] * len(plan["mode"])
        rows = [i for i, m in enumerate(plan["mode"]) if m == TRACK]
        weight = float(self.settings.smoothing)
        if weight >= 1.0 or not rows:
            return R, t, far
        from rfmpose.tracking.motion import smooth

        R, t = R.clone(), t.clone()
        symmetric = torch.tensor([CATEGORIES[int(batch["category"][i])] in SYMMETRIC_CATEGORIES for i in rows])
        R_c = plan["seed_R"][rows].float()
        R_s, t_s, far_s = smooth(R_c, plan["seed_t"][rows].float(), R[rows].float(), t[rows].float(), weight,
                                 symmetric)
        for j, i in enumerate(rows):
            far[i] = bool(far_s[j])
            held = far[i] and not self.states[batch["keys"][i]].far
            R[i], t[i] = (R_c[j] if held else R_s[j]), t_s[j]
        return R, t, far

    def update(self, plan: dict[str, Any], outputs: dict[str, Any], batch: dict[str, Any],
               timing: dict[str, float]) -> list[dict[str, Any]]:
        """Store a frame's poses (``outputs`` of ``TrackingModule.predict_step``) as the new
        state; returns its records (``track.jsonl`` lines), the absent instances' ``lost`` ones
        last. ``timing``: ``frame_net_ms`` and ``frame_data_ms`` of the records."""
        keys: list[str] = batch["keys"]
        frame, frame_id = int(batch["frame_index"]), str(batch["frame_id"])
        R, t, far = self._smoothed(plan, outputs, batch)
        confidence = outputs.get("confidence")
        lines = []
        errors = (None, None)
        if keys and "R" in batch and "t" in batch:
            errors = pose_errors(R, t, batch["R"].detach().cpu().float(), batch["t"].detach().cpu().float(),
                                 batch["category"].cpu(), batch.get("handle_visible", torch.ones(len(keys), dtype=torch.bool)).cpu())
        centroids = batch["points"].detach().float().mean(1).cpu() if keys else None
        for i, key in enumerate(keys):
            mode = plan["mode"][i]
            category = int(batch["category"][i])
            conf = None
            if confidence is not None and bool(torch.isfinite(confidence[i])):
                conf = float(confidence[i])
            points = batch["points"][i].detach().cpu().numpy().copy() if self.settings.motion == "icp" else None
            self.states[key] = InstanceState(R[i].clone(), t[i].clone(), centroids[i].clone(),
                                             category, frame, confidence=conf, points=points, far=far[i])
            state = TRACKED if mode == TRACK else (REINITIALISED if plan["reinit"][i] else NEW)
            rec = {
                "frame": frame, "frame_id": frame_id, "instance": key,
                "instance_id": int(batch["instance_id"][i]) if "instance_id" in batch else None,
                "category": CATEGORIES[category],
                "status": TRACK if mode == TRACK else "init",
                "state": state,
                "init": None if mode == TRACK else mode,
                "reinit": bool(plan["reinit"][i]),
                "scored": mode in (TRACK, DETECT) and errors[0] is not None,
                "R": _floats(R[i]), "t": _floats(t[i]),
                **timing,
                "num_instances": len(keys),
            }
            size = outputs.get("size")
            if size is not None and bool(torch.isfinite(size[i]).all()):
                rec["size"] = _floats(size[i])
            if conf is not None and mode != GT_NOISE:
                rec["confidence"] = round(conf, 4)
            if errors[0] is not None:
                rec["rot_err"] = round(float(errors[0][i]), 5)
                rec["trans_err"] = round(float(errors[1][i]), 5)
            lines.append(rec)
        present = set(keys)
        for key, state in self.states.items():
            if key in present:
                continue
            state.lost = True
            lines.append({
                "frame": frame, "frame_id": frame_id, "instance": key, "instance_id": None,
                "category": CATEGORIES[state.category], "status": "lost", "state": LOST, "init": None,
                "reinit": False, "scored": False, "R": _floats(state.R), "t": _floats(state.t),
                **timing, "num_instances": len(keys), "last_frame": state.last_frame,
            })
        return lines
