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


def backproject(depth_mm: np.ndarray, select: np.ndarray, intr: Intrinsics,
                origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Camera-frame points ``(M, 3)`` float32 (metres) of the selected pixels with depth > 0.

    ``origin`` is the image row and column of ``depth_mm[0, 0]`` when the arrays are a window of
    the image (the points are the same as the whole image's, in the same order).
    """
    v, u = np.nonzero(select & (depth_mm > 0))
    depth_mm = depth_mm[v, u]
    v, u = v + origin[0], u + origin[1]
    z = depth_mm.astype(np.float64) / 1000.0
    x = (u - intr.cx) * z / intr.fx
    y = (v - intr.cy) * z / intr.fy
    return np.stack([x, y, z], 1).astype(np.float32)


def parse_intrinsics(value: str) -> "Intrinsics":
    """Pinhole intrinsics from ``"fx,fy,cx,cy"`` or a file.

    A file is JSON (``{"fx", "fy", "cx", "cy"}`` or ``{"K": 3×3}``) or text holding four numbers
    ``fx fy cx cy`` or a 3×3 matrix.

    Raises:
        UserError: Unreadable, or not four positive focal lengths / finite centres.
    """
    import json
    from pathlib import Path

    from rfmpose.errors import UserError

    text = str(value).strip()
    path = Path(text).expanduser()
    source = f"--intrinsics {text}"
    numbers: list[float] | None = None
    if path.is_file():
        try:
            content = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise UserError(f"{source}: cannot read the file ({type(exc).__name__}: {exc})") from None
        if path.suffix.lower() == ".json":
            try:
                obj = json.loads(content)
                if isinstance(obj, dict) and "K" in obj:
                    k = np.asarray(obj["K"], dtype=float).reshape(3, 3)
                    numbers = [k[0, 0], k[1, 1], k[0, 2], k[1, 2]]
                elif isinstance(obj, dict):
                    numbers = [float(obj[key]) for key in ("fx", "fy", "cx", "cy")]
                else:
                    numbers = [float(v) for v in obj]
            except (ValueError, KeyError, TypeError) as exc:
                raise UserError(f"{source}: expected JSON with fx, fy, cx, cy or a 3x3 K "
                                f"({type(exc).__name__}: {exc})") from None
        else:
            try:
                flat = [float(v) for v in content.replace(",", " ").split()]
            except ValueError:
                raise UserError(f"{source}: expected 4 numbers (fx fy cx cy) or a 3x3 matrix") from None
            if len(flat) == 9:
                numbers = [flat[0], flat[4], flat[2], flat[5]]
            else:
                numbers = flat
    else:
        try:
            numbers = [float(v) for v in text.split(",")]
        except ValueError:
            raise UserError(f"{source}: expected fx,fy,cx,cy (four numbers) or an existing "
                            f".txt/.json file") from None
    if numbers is None or len(numbers) != 4:
        raise UserError(f"{source}: expected 4 values fx,fy,cx,cy, got {0 if numbers is None else len(numbers)}")
    fx, fy, cx, cy = numbers
    if not all(np.isfinite(numbers)) or fx <= 0 or fy <= 0:
        raise UserError(f"{source}: fx and fy must be positive and all values finite, got {numbers}")
    return Intrinsics(fx, fy, cx, cy)
