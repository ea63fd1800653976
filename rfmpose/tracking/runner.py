"""Run tracking over a sequence: ``trainer.predict`` with the wrapper and the callback.

:func:`track_sequence` is what ``rfmpose track`` calls and what tests drive directly.
"""

from __future__ import annotations

import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
from torch.utils.data import DataLoader

from rfmpose.inference.settings import from_config
from rfmpose.tracking.callback import TrackingCallback
from rfmpose.tracking.module import INIT_MODES, FrameDataset, TrackingModule, TrackSettings


def settings_from_config(cfg: Any, labelled: bool = True) -> TrackSettings:
    """:class:`TrackSettings` of a composed config (``cfg.track``, its inference settings
    :func:`~rfmpose.inference.settings.from_config`, ``seed``).

    ``track.steps: null`` keeps the single-frame step size: ``round((1 − t0)·sampling.steps)``;
    ``track.init: auto`` is ``gt_noise`` for a ``labelled`` sequence, else ``detect``.
    """
    from rfmpose.config import int_setting

    tr = cfg.track
    detect = from_config(cfg)
    t0 = float(tr.start_time)
    steps = tr.get("steps")
    steps = max(1, round((1.0 - t0) * detect.steps)) if steps is None else int_setting("track.steps", steps)
    init = str(tr.init)
    if init not in ("auto", *INIT_MODES):
        raise ValueError(f"track.init must be one of auto, {', '.join(INIT_MODES)}, got {init!r}")
    if init == "gt_noise" and not labelled:
        raise ValueError("track.init=gt_noise starts from the perturbed ground truth, and this sequence has no "
                         "label files; use track.init=detect (the default without labels)")
    if init == "auto":
        init = "gt_noise" if labelled else "detect"
    return TrackSettings(
        init=init, start_time=t0, num_candidates=int_setting("track.num_candidates", tr.num_candidates),
        steps=steps, detect=detect, rot_noise_deg=float(tr.get("rot_noise_deg", 5.0)),
        trans_noise_cm=float(tr.get("trans_noise_cm", 3.0)), seed=int(cfg.get("seed", 0)),
        reinit_confidence=None if (rc := tr.get("reinit_confidence", TrackSettings.reinit_confidence)) is None
        else float(rc),
        num_points=None if tr.get("num_points") is None else int_setting("track.num_points", tr.num_points),
        turns=int_setting("track.turns", tr.get("turns", TrackSettings.turns), minimum=0),
        motion=str(tr.get("motion", TrackSettings.motion)),
        smoothing=float(tr.get("smoothing", TrackSettings.smoothing)),
    )


class FrameProgress(L.Callback):
    """Counts the tracked frames (:func:`rfmpose.progress.progress`)."""

    def __init__(self, total: int) -> None:
        self.total, self.bar = total, None

    def on_predict_start(self, trainer: Any, module: Any) -> None:
        """Open the counter."""
        from rfmpose.progress import progress

        self.bar = progress(self.total, "tracking", "frame")

    def on_predict_batch_end(self, trainer: Any, module: Any, outputs: Any, batch: Any, batch_idx: int,
                             dataloader_idx: int = 0) -> None:
        """One frame more."""
        self.bar.update(1)

    def on_predict_end(self, trainer: Any, module: Any) -> None:
        """The final report."""
        self.bar.close()


def track_sequence(model: Any, frames: Sequence[Any], run_dir: str | Path, settings: TrackSettings, device: str = "cpu",
                   info: dict[str, Any] | None = None, callbacks: Sequence[L.Callback] = (),
                   networks: Any = None, progress: bool = False,
                   files: dict[str, str | bytes] | None = None, workers: int = 0) -> TrackingCallback:
    """Track every instance of ``frames`` with ``model`` (a :class:`~rfmpose.models.pose_model.PoseModel`).

    Args:
        model: The model.
        frames: A :class:`~rfmpose.data.sequences.FrameSource` or a list of ``SequenceFrame``.
        run_dir: Where ``track.jsonl`` and ``summary.json`` go.
        settings: Sampling and initialisation settings (with the ranker and aggregator).
        device: ``cpu`` or ``cuda``.
        info: Extra entries of ``summary.json``.
        callbacks: More Lightning callbacks (run after the tracking callback).
        networks: The runner of the model's networks (``PoseEstimator.networks``, a backend's);
            None: the model's modules in torch.
        progress: Report the frames done and the time left on stderr (:mod:`rfmpose.progress`).
        files: More files of the run (name in ``run_dir`` -> content: ``config.yaml``), put in
            place with ``track.jsonl`` and ``summary.json`` when the run completes.
        workers: Processes that read the next frames while the networks run (0: read each frame
            in this process before its networks).

    Returns:
        The :class:`TrackingCallback` (``records``, ``summary``, ``states``).

    Raises:
        KeyboardInterrupt: On Ctrl-C, with the SIGINT handler restored; as after any error, the
            run wrote nothing (its staging file is removed) and ``run_dir`` is as it was.
    """
    module = TrackingModule(model, settings, networks=networks)
    module.eval()
    callback = TrackingCallback(run_dir, settings, info=info, files=files)
    dataset = FrameDataset(frames)
    loader = DataLoader(dataset, batch_size=None, shuffle=False, num_workers=int(workers))
    if progress:
        callbacks = [*callbacks, FrameProgress(len(dataset))]
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch.accelerators.cuda"):
        logging.getLogger(name).setLevel(logging.WARNING)
    trainer = L.Trainer(
        accelerator="gpu" if str(device).startswith("cuda") else "cpu", devices=1, logger=False,
        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
        callbacks=[callback, *callbacks], default_root_dir=str(run_dir),
    )
    handler = signal.getsignal(signal.SIGINT)
    try:
        trainer.predict(module, dataloaders=loader, return_predictions=False)
    except SystemExit:
        # Lightning turns Ctrl-C into sys.exit(1) after its callbacks ran; give the caller the
        # KeyboardInterrupt back (the CLI prints "interrupted", exit code 130).
        if not callback.interrupted:
            raise
        frames_done = len({r["frame"] for r in callback.records})
        print(f"tracking interrupted after {frames_done} frames; nothing was written ({callback.run_dir} "
              "was left as it was)", file=sys.stderr)
        raise KeyboardInterrupt from None
    finally:
        if signal.getsignal(signal.SIGINT) != handler and handler is not None:
            signal.signal(signal.SIGINT, handler)
    return callback
