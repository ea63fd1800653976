"""The tracking callback on ``trainer.predict``: ``rfmpose track``'s output around the shared state.

:class:`TrackingCallback` runs with :class:`rfmpose.tracking.module.TrackingModule` over a
``DataLoader(FrameDataset(frames), batch_size=None)`` (one batch = one frame):

- ``on_predict_batch_start`` plans the frame (:meth:`rfmpose.tracking.state.TrackState.plan`:
  track, initialise or re-initialise each instance);
- ``on_predict_batch_end`` stores the poses as the new state
  (:meth:`~rfmpose.tracking.state.TrackState.update`) and appends its records, one JSON line per
  instance, to ``track.jsonl`` (flushed per frame, so an interrupted run keeps every finished
  frame);
- ``on_predict_end`` writes ``summary.json`` atomically (:func:`rfmpose.tracking.summary.summarize`).

The streaming :class:`~rfmpose.tracking.tracker.Tracker` runs the same state and module frame
by frame, without Lightning's loop.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import lightning as L

from rfmpose.fileio import write_json
from rfmpose.tracking.module import TrackSettings
from rfmpose.tracking.state import InstanceState, TrackState, perturb_pose  # noqa: F401  (re-exported)
from rfmpose.tracking.summary import summarize

TRACK_FILE = "track.jsonl"
SUMMARY_FILE = "summary.json"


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
        self.track_state = TrackState(settings)
        self.records: list[dict[str, Any]] = []
        self.summary: dict[str, Any] | None = None
        self._fh = None
        self._plan: dict[str, Any] | None = None
        self.interrupted = False

    # -- lifecycle ------------------------------------------------------------------------------
    def on_predict_start(self, trainer, pl_module) -> None:
        """Reset the state, open ``track.jsonl`` (truncated) and start the clocks."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.track_state.reset()
        self.records, self.summary = [], None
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
    @property
    def states(self) -> dict[str, Any]:
        """Instance key → :class:`~rfmpose.tracking.state.InstanceState`."""
        return self.track_state.states

    def plan(self, batch: dict[str, Any]) -> dict[str, Any]:
        """What to do with each instance of a frame batch (:meth:`TrackState.plan`)."""
        return self.track_state.plan(batch)

    def on_predict_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0) -> None:
        """Write the frame's plan into ``batch["track"]`` for ``TrackingModule.predict_step``."""
        self._plan = batch["track"] = self.plan(batch)

    def on_predict_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        """Update the state, stream the frame's lines, accumulate the timing."""
        plan = self._plan or batch["track"]
        net_ms = 1000.0 * float(outputs["net_time"])
        data_ms = 1000.0 * float(batch.get("data_time", 0.0))
        self.timing["frames"] += 1
        self.timing["network_s"] += float(outputs["net_time"])
        self.timing["data_s"] += float(batch.get("data_time", 0.0))
        self.timing["network_frames"] += int(bool(outputs["ran_network"]))
        lines = self.track_state.update(plan, outputs, batch, {"frame_net_ms": round(net_ms, 3),
                                                             "frame_data_ms": round(data_ms, 3)})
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


