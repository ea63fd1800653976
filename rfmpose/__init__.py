"""rfmpose: fast category-level 6D object pose estimation and tracking with RFM-Pose.

Importing ``rfmpose`` is cheap: torch and the models load only when a component is used.
"""

from __future__ import annotations

__version__ = "0.1.0"
