"""rfmpose: fast category-level 6D object pose estimation and tracking with RFM-Pose.

Importing ``rfmpose`` is cheap: torch and the models load only when a component is used.
"""

from __future__ import annotations

from rfmpose.version import __version__

__all__ = ["PoseEstimator", "Tracker", "__version__"]


def __getattr__(name: str):
    """Lazy exports: ``rfmpose.PoseEstimator`` imports :mod:`rfmpose.api` on first use,
    ``rfmpose.Tracker`` :mod:`rfmpose.tracking.tracker`."""
    if name == "PoseEstimator":
        from rfmpose.api import PoseEstimator

        return PoseEstimator
    if name == "Tracker":
        from rfmpose.tracking.tracker import Tracker

        return Tracker
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
