"""Pinhole camera geometry: intrinsics of the NOCS cameras and depth back-projection."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a ``width × height`` image."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 640
    height: int = 480

    def matrix(self) -> np.ndarray:
        """The ``(3, 3)`` camera matrix ``K``."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


REAL_INTRINSICS = Intrinsics(591.0125, 590.16775, 322.525, 244.11084)
CAMERA_INTRINSICS = Intrinsics(577.5, 577.5, 319.5, 239.5)


def backproject(depth_mm: np.ndarray, select: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Camera-frame points ``(M, 3)`` float32 (metres) of the selected pixels with depth > 0."""
    v, u = np.nonzero(select & (depth_mm > 0))
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    x = (u - intr.cx) * z / intr.fx
    y = (v - intr.cy) * z / intr.fy
    return np.stack([x, y, z], 1).astype(np.float32)
