"""Category-level pose tracking with the single-frame modules (``rfmpose track --seq``).

- :mod:`rfmpose.tracking.module`: :class:`TrackingModule` (the frame's ``predict_step`` over a
  trained FM/PPO module), :class:`FrameDataset`, :class:`TrackSettings`;
- :mod:`rfmpose.tracking.state`: :class:`TrackState` (the per-instance state and its rules);
- :mod:`rfmpose.tracking.callback`: :class:`TrackingCallback` (``rfmpose track``'s streamed
  ``track.jsonl`` and ``summary.json`` around the state);
- :mod:`rfmpose.tracking.tracker`: :class:`Tracker`, the streaming API (one frame at a time);
- :mod:`rfmpose.tracking.summary`: :func:`summarize`, :func:`format_summary`;
- :mod:`rfmpose.tracking.runner`: :func:`track_sequence`, :func:`settings_from_config`.
"""

from rfmpose.tracking.callback import SUMMARY_FILE, TRACK_FILE, TrackingCallback
from rfmpose.tracking.state import InstanceState, TrackState, perturb_pose
from rfmpose.tracking.module import FrameDataset, TrackingModule, TrackSettings, collate_frame
from rfmpose.tracking.runner import settings_from_config, track_sequence
from rfmpose.tracking.summary import format_summary, summarize
from rfmpose.tracking.tracker import TrackedObject, Tracker

__all__ = [
    "SUMMARY_FILE", "TRACK_FILE", "FrameDataset", "InstanceState", "TrackSettings", "TrackingCallback",
    "TrackState", "TrackedObject", "Tracker", "TrackingModule", "collate_frame", "format_summary", "perturb_pose", "settings_from_config",
    "summarize", "track_sequence",
]
