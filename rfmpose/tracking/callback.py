"""The streaming tracking callback on ``trainer.predict``: per-instance state and output.

:class:`TrackingCallback` runs with :class:`rfmpose.tracking.module.TrackingModule` over a
``DataLoader(FrameDataset(frames), batch_size=None)`` (one batch = one frame):

- ``on_predict_batch_start`` plans the frame: an instance with a live state is *tracked* from
  its previous pose, re-centred on the new observed centroid (``t_seed = t_prev − c_prev +
  c_new``, the rotation kept), i.e. the same pose vector relative to the cloud; an instance seen
  for the first time, or back after frames with too few points, is (re-)initialised from
  ``track.init``: ``gt_noise`` (CAPTRA: the frame's ground truth rotated by |N(0,1)|·5° about a
  random axis and shifted by N(0,1)·3 cm in a random direction, seeded) or ``detect`` (a full
  single-frame estimate);
- ``on_predict_batch_end`` stores the poses as the new state, and appends one JSON line per
  instance to ``track.jsonl`` (flushed per frame, so an interrupted run keeps every finished
  frame); an instance absent from the frame keeps its last pose and gets a ``"lost"`` line;
- ``on_predict_end`` writes ``summary.json`` atomically (:func:`rfmpose.tracking.summary.summarize`).

Lines with ``"scored": true`` enter the metrics: tracked frames and ``detect`` initialisations
(predictions); ``gt_noise`` initialisations are given, not predicted, and are not scored.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import Tensor

from rfmpose.categories import CATEGORIES
from rfmpose.errors import UserError
from rfmpose.fileio import write_json
from rfmpose.geometry.rotations import perturb_rotation
from rfmpose.metrics.errors import pose_errors
from rfmpose.tracking.module import DETECT, GT_NOISE, TRACK, TrackSettings
from rfmpose.tracking.summary import summarize

TRACK_FILE = "track.jsonl"
SUMMARY_FILE = "summary.json"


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
    """

    R: Tensor
    t: Tensor
    centroid: Tensor
    category: int
    last_frame: int
    lost: bool = False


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


class TrackingCallback(L.Callback):
    """Per-instance state, streamed ``track.jsonl`` and ``summary.json`` of a tracking run.

    Args:
        run_dir: Output folder (made if missing).
        settings: :class:`~rfmpose.tracking.module.TrackSettings` (init mode, perturbation,
            seed).
        info: Extra entries of ``summary.json`` (sequence, checkpoint, ...).

    Attributes:
        states: Instance key → :class:`InstanceState`.
        records: The lines written so far (dicts).
        summary: ``summary.json``'s content once the run has ended.
    """

    def __init__(self, run_dir: str | Path, settings: TrackSettings,
                 info: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.run_dir = Path(run_dir)
        self.settings = settings
        self.info = dict(info or {})
        self.track_path = self.run_dir / TRACK_FILE
        self.summary_path = self.run_dir / SUMMARY_FILE
        self.states: dict[str, InstanceState] = {}
        self.records: list[dict[str, Any]] = []
        self.summary: dict[str, Any] | None = None
        self._fh = None
        self._plan: dict[str, Any] | None = None
        self.interrupted = False

    # -- lifecycle ------------------------------------------------------------------------------
    def on_predict_start(self, trainer, pl_module) -> None:
        """Reset the state, open ``track.jsonl`` (truncated) and start the clocks."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.states, self.records, self.summary = {}, [], None
        self.generator = torch.Generator().manual_seed(int(self.settings.seed))
        self.timing = {"network_s": 0.0, "data_s": 0.0, "frames": 0, "network_frames": 0}
        self._fh = open(self.track_path, "w", encoding="utf-8")
        self._start = time.perf_counter()

    def _close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def on_exception(self, trainer, pl_module, exception) -> None:
        """Close ``track.jsonl``: every finished frame is already in it."""
        self.interrupted = isinstance(exception, KeyboardInterrupt)
        self._close()

    # -- per frame ------------------------------------------------------------------------------
    def plan(self, batch: dict[str, Any]) -> dict[str, Any]:
        """What to do with each instance of a frame batch, and its seed pose."""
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
            if state is not None and not state.lost:
                modes.append(TRACK)
                seed_R[i] = state.R
                seed_t[i] = state.t - state.centroid + centroids[i]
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

    def on_predict_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        """Write the frame's plan into ``batch["track"]`` for ``TrackingModule.predict_step``."""
        self._plan = batch["track"] = self.plan(batch)

    def on_predict_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        """Update the state, stream the frame's lines, accumulate the timing."""
        plan = self._plan or batch["track"]
        keys: list[str] = batch["keys"]
        frame, frame_id = int(batch["frame_index"]), str(batch["frame_id"])
        net_ms = 1000.0 * float(outputs["net_time"])
        data_ms = 1000.0 * float(batch.get("data_time", 0.0))
        self.timing["frames"] += 1
        self.timing["network_s"] += float(outputs["net_time"])
        self.timing["data_s"] += float(batch.get("data_time", 0.0))
        self.timing["network_frames"] += int(bool(outputs["ran_network"]))
        R, t = outputs["R"], outputs["t"]
        lines = []
        errors = (None, None)
        if keys and "R" in batch and "t" in batch:
            errors = pose_errors(R, t, batch["R"].detach().cpu().float(), batch["t"].detach().cpu().float(),
                                 batch["category"].cpu(), batch.get("handle_visible", torch.ones(len(keys), dtype=torch.bool)).cpu())
        centroids = batch["points"].detach().float().mean(1).cpu() if keys else None
        for i, key in enumerate(keys):
            mode = plan["mode"][i]
            category = int(batch["category"][i])
            self.states[key] = InstanceState(R[i].clone(), t[i].clone(), centroids[i].clone(),
                                             category, frame)
            rec = {
                "frame": frame, "frame_id": frame_id, "instance": key,
                "instance_id": int(batch["instance_id"][i]) if "instance_id" in batch else None,
                "category": CATEGORIES[category],
                "status": TRACK if mode == TRACK else "init",
                "init": None if mode == TRACK else mode,
                "reinit": bool(plan["reinit"][i]),
                "scored": mode in (TRACK, DETECT) and errors[0] is not None,
                "R": _floats(R[i]), "t": _floats(t[i]),
                "frame_net_ms": round(net_ms, 3), "frame_data_ms": round(data_ms, 3),
                "num_instances": len(keys),
            }
            size = outputs.get("size")
            if size is not None and bool(torch.isfinite(size[i]).all()):
                rec["size"] = _floats(size[i])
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
                "category": CATEGORIES[state.category], "status": "lost", "init": None,
                "reinit": False, "scored": False, "R": _floats(state.R), "t": _floats(state.t),
                "frame_net_ms": round(net_ms, 3), "frame_data_ms": round(data_ms, 3),
                "num_instances": len(keys), "last_frame": state.last_frame,
            })
        self.records.extend(lines)
        if self._fh is not None:
            # One write per frame, then a flush: a crash never leaves half a frame behind.
            self._fh.write("".join(json.dumps(rec) + "\n" for rec in lines))
            self._fh.flush()
        self._plan = None

    def on_predict_end(self, trainer, pl_module) -> None:
        """Close ``track.jsonl`` and write ``summary.json`` atomically."""
        self._close()
        timing = dict(self.timing, wall_s=time.perf_counter() - self._start)
        self.summary = {**self.info, **summarize(self.records, timing)}
        write_json(self.summary_path, self.summary)


