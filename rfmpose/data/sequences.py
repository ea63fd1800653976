"""Ordered per-frame sources for tracking: a REAL275 test scene, a synthetic sequence, or a
recording of your own (depth, mask and meta files, no labels).

A scene folder (``<root>/Real/test/scene_1``, a synthetic world's ``<root>/seq/scene_1``, or any
folder of ``NNNN_depth.png``, ``NNNN_mask.png``, ``NNNN_meta.txt``) yields its frames in order; each frame carries the object samples (the contract's dicts) of the
instances visible in it with at least ``min_pixels`` mask pixels, keyed by model name (the
instance's identity across frames; ``model#inst_id`` if a model appears twice in a scene).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from rfmpose.data.crops import BOX_KEYS, FIELD_KEYS, MIN_POINTS, crop_frame, unlabelled_crops
from rfmpose.data.dataset import sample_points, to_sample
from rfmpose.data.frames import KINDS, detect_kind, frame_id
from rfmpose.data.readers import label_file, read_meta
from rfmpose.errors import UserError


@dataclass
class SequenceFrame:
    """One frame of a sequence.

    Attributes:
        index: Position in the sequence (0-based).
        frame_id: ``Real/test/scene_1/0000``-style id.
        samples: Object samples keyed by instance key (model name).
    """

    index: int
    frame_id: str
    samples: dict[str, dict[str, Any]]


def _check_world(scene_dir: Path) -> None:
    """Refuse a synthetic sequence whose world (``world.json`` above it) has another version."""
    from rfmpose.data.synth import load_world_info

    scene_dir = scene_dir.resolve()
    for root in (scene_dir.parent.parent, scene_dir.parent.parent.parent):
        if (root / "world.json").exists():
            load_world_info(root)
            return


class FrameSource:
    """Iterate a scene folder frame by frame, in frame-number order.

    Args:
        scene_dir: The scene folder.
        num_points: Points per object sample.
        kind: ``real``, ``camera`` or ``synth`` (detected from the path when None).
        min_pixels: An instance enters a frame's samples with at least this many mask pixels
            (CAPTRA's 50).
        min_points: ... and at least this many valid depth points.
        seed: Seed of the per-frame point sampling (deterministic).
        intrinsics: The camera (:class:`~rfmpose.data.camera.Intrinsics`); None: the folder's
            ``intrinsics.json`` or ``intrinsics.txt`` (:func:`~rfmpose.data.camera.parse_intrinsics`)
            if it has one, else the kind's (REAL275's or CAMERA's). A frame's own
            ``NNNN_intrinsics.json`` / ``.txt`` wins over all of them for that frame.

    Frames with a label file (``_label.json`` or ``_label.pkl``) give samples with the ground truth (``R``, ``t``, ``size``, ...);
    frames without one (what a robot records: depth, mask and the meta file naming each mask
    id's category) give samples with the cloud, ``category`` and ``instance_id`` only.
    """

    def __init__(self, scene_dir: str | Path, num_points: int = 1024, kind: str | None = None,
                 min_pixels: int = 50, min_points: int = MIN_POINTS, seed: int = 0,
                 intrinsics: Any = None) -> None:
        self.scene_dir = Path(scene_dir)
        if not self.scene_dir.is_dir():
            raise UserError(f"sequence folder {self.scene_dir} does not exist")
        self.prefixes = sorted(p.with_name(p.name[: -len("_meta.txt")])
                               for p in self.scene_dir.glob("*_meta.txt"))
        if not self.prefixes:
            raise UserError(f"no frames (NNNN_meta.txt) in sequence folder {self.scene_dir}")
        self.kind = kind or detect_kind(self.scene_dir.parent)
        if self.kind == "synth":
            _check_world(self.scene_dir)
        self.num_points, self.min_pixels, self.min_points = num_points, min_pixels, min_points
        self.seed = seed
        self.intrinsics = intrinsics if intrinsics is not None else folder_intrinsics(self.scene_dir)
        self.skipped = 0
        self._keys = self._instance_keys()

    def frame_intrinsics(self, prefix: Path) -> Any:
        """The camera of one frame: its ``NNNN_intrinsics.json`` / ``.txt`` if it has one (a
        camera that zooms or changes resolution), else the sequence's."""
        from rfmpose.data.camera import parse_intrinsics

        for suffix in ("_intrinsics.json", "_intrinsics.txt"):
            if Path(f"{prefix}{suffix}").is_file():
                return parse_intrinsics(f"{prefix}{suffix}")
        return self.intrinsics if self.intrinsics is not None else KINDS[self.kind][1]

    @property
    def labelled(self) -> bool:
        """Whether the first frame has a label file (ground truth to score against)."""
        return label_file(self.prefixes[0]) is not None

    def _instance_keys(self) -> dict[int, str]:
        meta = read_meta(f"{self.prefixes[0]}_meta.txt")
        names = [m for _, _, m in meta]
        return {i: (m if names.count(m) == 1 else f"{m}#{i}") for i, _, m in meta}

    def instances(self) -> list[str]:
        """Keys of the scene's instances (from the first frame's meta file)."""
        return list(self._keys.values())

    def __len__(self) -> int:
        return len(self.prefixes)

    def __getitem__(self, index: int) -> SequenceFrame:
        prefix = self.prefixes[index]
        intr = self.frame_intrinsics(prefix)
        if label_file(prefix) is not None:
            crops, skipped = crop_frame(prefix, self.kind, self.min_points, None, None, self.min_pixels,
                                        intrinsics=intr)
        else:
            crops, skipped = unlabelled_crops(prefix, frame_id(prefix, self.kind), intr, self.min_points,
                                              self.min_pixels)
        self.skipped += skipped
        samples = {self._keys.get(int(c["instance_id"]), f"{c['model']}#{int(c['instance_id'])}"):
                   crop_sample(c, self.num_points, self.seed, index) for c in crops}
        fid = crops[0]["frame_id"] if crops else f"{self.scene_dir.parent.name}/{self.scene_dir.name}/{prefix.name}"
        return SequenceFrame(index, fid, samples)

    def __iter__(self) -> Iterator[SequenceFrame]:
        for i in range(len(self)):
            yield self[i]


def folder_intrinsics(scene_dir: Path) -> Any:
    """The camera of a scene folder's ``intrinsics.json`` or ``intrinsics.txt``, or None."""
    from rfmpose.data.camera import parse_intrinsics

    for name in ("intrinsics.json", "intrinsics.txt"):
        if (scene_dir / name).is_file():
            return parse_intrinsics(str(scene_dir / name))
    return None


def crop_sample(crop: dict[str, Any], num_points: int, seed: int, index: int) -> dict[str, Any]:
    """The object sample of frame ``index``'s crop: its cloud resampled to ``num_points`` (seeded
    by the run seed, the frame and the instance id), with the ground truth where the crop has it."""
    rng = np.random.default_rng([seed, index, int(crop["instance_id"])])
    points = sample_points(crop["points"], num_points, rng)
    if "R" in crop:
        return to_sample({k: crop[k] for k in (*FIELD_KEYS, *BOX_KEYS, "frame_id") if k in crop}, points)
    return unlabelled_sample(crop, points)


def unlabelled_sample(crop: dict[str, Any], points: np.ndarray) -> dict[str, Any]:
    """The object sample of an unlabelled crop: points, category, instance id, frame id."""
    import torch

    return {"points": torch.as_tensor(np.ascontiguousarray(points, np.float32)),
            "category": torch.tensor(int(crop["category"]), dtype=torch.int64),
            "handle_visible": torch.tensor(True), "frame_id": str(crop["frame_id"]),
            "instance_id": torch.tensor(int(crop["instance_id"]), dtype=torch.int64)}


def list_sequences(split_dir: str | Path) -> list[Path]:
    """Scene folders of a split (``Real/test`` or a world's ``seq``), in natural order."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise UserError(f"sequence split folder {split_dir} does not exist")

    def key(p: Path):
        tail = p.name.rsplit("_", 1)[-1]
        return (int(tail) if tail.isdigit() else 1 << 30, p.name)

    return sorted((p for p in split_dir.iterdir() if p.is_dir() and any(p.glob("*_meta.txt"))), key=key)


def open_sequence(scene_dir: str | Path, num_points: int = 1024, min_pixels: int = 50, min_points: int = MIN_POINTS,
                  seed: int = 0, intrinsics: Any = None, objects: Any = None, models: Any = None) -> Any:
    """The frame source of a sequence folder: a BOP scene (it holds ``scene_camera.json``) as a
    :class:`BopFrameSource` of the ``objects`` map, any other as a :class:`FrameSource`.

    Raises:
        UserError: ``intrinsics`` or no ``objects`` for a BOP scene (its cameras are in
            scene_camera.json), or what the source raises.
    """
    if not (Path(scene_dir) / "scene_camera.json").is_file():
        return FrameSource(scene_dir, num_points, None, min_pixels, min_points, seed, intrinsics)
    if intrinsics is not None:
        raise UserError(f"--intrinsics: the BOP scene {scene_dir} has its cameras in scene_camera.json; drop it")
    if objects is None:
        raise UserError(f"the BOP scene {scene_dir} needs a map of its obj_ids to categories: add data=bop "
                        "data.objects='{1: mug, 5: bowl}' (or data.objects=FILE.yaml)")
    return BopFrameSource(scene_dir, objects, models, num_points, min_pixels, min_points, seed)


class BopFrameSource:
    """Iterate a BOP scene folder (:class:`rfmpose.data.bop.BopScene`) image by image, in image-id order.

    Args:
        scene_dir: The scene folder (``SPLIT/000001``).
        objects: The object map (:func:`rfmpose.data.bop.parse_object_map`) naming the category of
            each tracked obj_id.
        models: The ``models_info.json`` (None: ``SPLIT/../models/models_info.json``).
        num_points: Points per object sample (as for :class:`FrameSource`).
        min_pixels: Instances with fewer mask pixels are left out.
        min_points: Instances with fewer valid depth points are skipped (and counted).
        seed: Seed of the point sampling.

    Samples are keyed by model name (``obj_000005``, ``obj_000005#2`` for a second instance)
    and carry the ground truth where ``scene_gt.json`` has the poses.
    """

    def __init__(self, scene_dir: str | Path, objects: Any, models: Any = None, num_points: int = 1024,
                 min_pixels: int = 50, min_points: int = MIN_POINTS, seed: int = 0) -> None:
        from rfmpose.data.bop import BopScene, parse_object_map

        self.scene_dir = Path(scene_dir)
        models = Path(str(models)) if models else self.scene_dir.parent.parent / "models" / "models_info.json"
        self.scene = BopScene(self.scene_dir, parse_object_map(objects), models)
        self.num_points, self.min_pixels, self.min_points, self.seed = num_points, min_pixels, min_points, seed
        self.skipped = 0
        self._keys = self.scene.instance_keys()

    @property
    def labelled(self) -> bool:
        """Whether the first image has ground-truth poses to score against."""
        return self.scene.labelled

    def instances(self) -> list[str]:
        """Keys of the scene's mapped instances (from the first image)."""
        return list(self._keys.values())

    def __len__(self) -> int:
        return len(self.scene)

    def __getitem__(self, index: int) -> SequenceFrame:
        crops, counts = self.scene.frame_crops(index, self.min_points, self.min_pixels)
        self.skipped += counts["few_points"]
        samples = {self._keys.get(int(c["instance_id"]), f"{c['model']}#{int(c['instance_id'])}"):
                   crop_sample(c, self.num_points, self.seed, index) for c in crops}
        return SequenceFrame(index, self.scene.frame_id(self.scene.image_ids[index]), samples)

    def __iter__(self) -> Iterator[SequenceFrame]:
        for i in range(len(self)):
            yield self[i]
