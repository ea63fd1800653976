"""Split folders and frames of the SPD-processed NOCS layout: CAMERA25, REAL275 and rfmpose's
synthetic world.

A *split folder* holds scene folders of frames ``SCENE/NNNN_{depth,mask,meta,label}``:
``<root>/Real/test``, ``<root>/CAMERA/val`` or a synthetic world's ``<root>/test``. Its *kind*
(``real``, ``camera`` or ``synth``) gives the frame ids' first part and the intrinsics.
"""

from __future__ import annotations

import glob
from pathlib import Path

from rfmpose.data.camera import CAMERA_INTRINSICS, REAL_INTRINSICS
from rfmpose.errors import UserError

#: Source kinds: the first path part of their frame ids and their intrinsics.
KINDS = {"real": ("Real", REAL_INTRINSICS), "camera": ("CAMERA", CAMERA_INTRINSICS),
         "synth": ("synth", REAL_INTRINSICS)}


def detect_kind(split_dir: str | Path) -> str:
    """``camera`` under a ``CAMERA`` folder, ``synth`` inside a world with ``world.json``,
    ``real`` otherwise."""
    path = Path(split_dir).resolve()
    if "CAMERA" in path.parts:
        return "camera"
    if (path.parent / "world.json").exists() or (path.parent.parent / "world.json").exists():
        return "synth"
    return "real"


def list_frames(split_dir: str | Path) -> list[Path]:
    """Sorted frame prefixes (``SCENE/NNNN``) of a split folder, from its ``_meta.txt`` files."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise UserError(f"data folder {split_dir} does not exist; expected scene folders of "
                        "NNNN_{depth,mask,meta,label} files")
    metas = sorted(glob.glob(str(split_dir / "*" / "*_meta.txt")))
    return [Path(m[: -len("_meta.txt")]) for m in metas]


def frame_id(prefix: Path, kind: str) -> str:
    """``Real/test/scene_1/0000``-style id of a frame prefix."""
    return f"{KINDS[kind][0]}/{prefix.parent.parent.name}/{prefix.parent.name}/{prefix.name}"
