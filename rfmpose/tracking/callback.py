"""The tracking callback on ``trainer.predict``: ``rfmpose track``'s output around the shared state.

:class:`TrackingCallback` runs with :class:`rfmpose.tracking.module.TrackingModule` over a
``DataLoader(FrameDataset(frames), batch_size=None)`` (one batch = one frame):

- ``on_predict_batch_start`` plans the frame (:meth:`rfmpose.tracking.state.TrackState.plan`:
  track, initialise or re-initialise each instance);
- ``on_predict_batch_end`` stores the poses as the new state
  (:meth:`~rfmpose.tracking.state.TrackState.update`) and appends its records, one JSON line per
  instance, to the staging file of ``track.jsonl`` (a hidden ``.track.jsonl.*.tmp`` beside it,
  flushed per frame: :class:`rfmpose.fileio.StreamedFile`);
- ``on_predict_end`` puts ``track.jsonl``, ``summary.json``
  (:func:`rfmpose.tracking.summary.summarize`) and the run's other files (``config.yaml``) in
  place together (:func:`rfmpose.fileio.write_files`): a run folder holds one run's files, never
  a mix. A run that stops early (an error, Ctrl-C) removes its staging file and leaves the
  folder as it was.

The streaming :class:`~rfmpose.tracking.tracker.Tracker` runs the same state and module frame
by frame, without Lightning's loop.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import lightning as L

from rfmpose.errors import UserError
from rfmpose.fileio import StreamedFile, check_writable, json_safe, write_files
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
        files: More files of the run (name in ``run_dir`` -> content, e.g. ``config.yaml``),
            put in place with ``track.jsonl`` and ``summary.json``.

    Attributes:
        states: Instance key → :class:`InstanceState`.
        records: The lines written so far (dicts).
        summary: ``summary.json``'s content once the run has ended.
    """

    def __init__(self, run_dir: str | Path, settings: TrackSettings,
                 info: dict[str, Any] | None = None, files: dict[str, str | bytes] | None = None) -> None:
        super().__init__()
        self.run_dir = Path(run_dir)
        self.settings = settings
        self.info = dict(info or {})
        self.track_path = self.run_dir / TRACK_FILE
        self.summary_path = self.run_dir / SUMMARY_FILE
        self.files = {self.run_dir / name: data for name, data in (files or {}).items()}
        self.track_state = TrackState(settings)
        self.records: list[dict[str, Any]] = []
        self.summary: dict[str, Any] | None = None
        self._stream: StreamedFile | None = None
        self._plan: dict[str, Any] | None = None
        self.interrupted = False

    # -- lifecycle ------------------------------------------------------------------------------
    @property
    def stream_path(self) -> Path | None:
        """The staging file ``track.jsonl``'s lines stream into during the run (None outside one)."""
        return None if self._stream is None else Path(self._stream.staging)

    def on_predict_start(self, trainer, pl_module) -> None:
        """Check every output, reset the state, open the staging file of ``track.jsonl`` and
        start the clocks.

        Raises:
            UserError: An output :func:`~rfmpose.fileio.check_writable` refuses (a link, a
                device, read-only): nothing is written.
        """
        for path in (self.summary_path, *self.files):
            check_writable(path)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.track_state.reset()
        self.records, self.summary = [], None
        self.timing = {"network_s": 0.0, "data_s": 0.0, "frames": 0, "network_frames": 0}
        self._stream = StreamedFile(self.track_path)
        self._start = time.perf_counter()

    def _discard(self) -> None:
        if self._stream is not None:
            self._stream.discard()
            self._stream = None

    def on_exception(self, trainer, pl_module, exception) -> None:
        """A run that stops early writes nothing: its staging file is removed, the folder left as it was."""
        self.interrupted = isinstance(exception, KeyboardInterrupt)
        self._discard()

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
        if self._stream is not None:
            # One write per frame, then a flush: a reader never sees half a frame.
            self._stream.write("".join(json.dumps(rec) + "\n" for rec in lines))
        self._plan = None

    def on_predict_end(self, trainer, pl_module) -> None:
        """Put ``track.jsonl``, ``summary.json`` and the run's other files in place together.

        Raises:
            UserError: A write that failed (a full disk): the folder is left as it was.
        """
        timing = dict(self.timing, wall_s=time.perf_counter() - self._start)
        self.summary = {**self.info, **summarize(self.records, timing)}
        summary = json.dumps(json_safe(self.summary), indent=2, allow_nan=False) + "\n"
        try:
            write_files({self.summary_path: summary, **self.files}, streamed=[self._stream])
        except OSError as exc:
            raise UserError(f"run_dir={self.run_dir}: cannot write the tracking results ({exc.strerror or exc}); "
                            "the folder was left as it was") from None
        finally:
            self._discard()


