"""Evaluation metrics of the NOCS / REAL275 protocol (``docs/evaluation.md``).

- :mod:`~rfmpose.metrics.errors`: per-instance rotation (°) and translation (cm) errors;
- :class:`PoseAccuracy`: accuracy at 5°2cm … 10°5cm per category and averaged, mean errors;
- :class:`NocsMAP`: NOCS-style mAP with detection scores (pose grid and 3D IoU);
- :class:`TrackingMetrics`: CAPTRA tracking metrics;
- :mod:`~rfmpose.metrics.report`: the paper-style tables.
"""

from rfmpose.metrics.errors import (
    DEFAULT_THRESHOLDS,
    pose_errors,
    rotation_error_deg,
    symmetric_mask,
    translation_error_cm,
)
from rfmpose.metrics.nocs_map import GENPOSE_DEGREES, GENPOSE_SHIFTS, NocsMAP, voc_ap
from rfmpose.metrics.pose_accuracy import PoseAccuracy
from rfmpose.metrics.report import format_category_table, format_table
from rfmpose.metrics.tracking import TrackingMetrics

__all__ = [
    "DEFAULT_THRESHOLDS",
    "GENPOSE_DEGREES",
    "GENPOSE_SHIFTS",
    "NocsMAP",
    "PoseAccuracy",
    "TrackingMetrics",
    "format_category_table",
    "format_table",
    "pose_errors",
    "rotation_error_deg",
    "symmetric_mask",
    "translation_error_cm",
    "voc_ap",
]
