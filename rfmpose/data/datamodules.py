"""Registered data modules (registry kind ``datamodule``): ``synth``, ``nocs``, ``omni6dpose``.

Constructor keyword arguments are the keys of ``configs/data/<name>.yaml`` (minus ``name``).
Every loader yields batches of the object samples of ``docs/developer/contracts.md``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch.utils.data import ConcatDataset, DataLoader

from rfmpose.config import to_plain as _plain
from rfmpose.data.augment import build_augment
from rfmpose.data.crops import build_cropset
from rfmpose.data.dataset import NoisyCrops, ObjectDataset
from rfmpose.errors import UserError
from rfmpose.registry import register


def _nonempty(cs, path) -> None:
    if len(cs) == 0:
        raise UserError(f"{path}: no object crops with at least the minimum number of points "
                        f"({cs.frames} frames read, {cs.skipped} instances too small)")


def noise_spec(spec: Any, key: str) -> dict | None:
    """A mask-noise spec as a mapping, or None for the exact masks (name ``none`` or strength 0)."""
    spec = _plain(spec)
    if spec is None or spec == "none":
        return None
    spec = {"name": spec} if isinstance(spec, str) else spec
    if not isinstance(spec, dict) or "name" not in spec:
        raise UserError(f"data.{key}={spec!r}; expected a mask-noise name or a mapping with a name "
                        "(e.g. {name: detector, strength: 1.0})")
    strength = spec.get("strength")
    if strength is not None and (not isinstance(strength, (int, float)) or isinstance(strength, bool) or strength < 0):
        raise UserError(f"data.{key}.strength={strength!r}; expected a number ≥ 0")
    return None if spec["name"] == "none" or strength == 0 else dict(spec)


class _ObjectDataModule(L.LightningDataModule):
    """Common loaders over train/val/test datasets set by ``setup``."""

    def __init__(self, num_points: int, batch_size: int, num_workers: int,
                 augment: dict | None, seed: int = 0, mask_noise: Any = None,
                 train_mask_noise: Any = None) -> None:
        super().__init__()
        if int(num_points) < 1:
            raise UserError(f"data.num_points={num_points}; expected a positive integer")
        self.num_points, self.batch_size = int(num_points), int(batch_size)
        self.num_workers, self.seed = int(num_workers), int(seed)
        self.augment = build_augment(_plain(augment))
        self.mask_noise = noise_spec(mask_noise, "mask_noise")
        self.train_mask_noise = noise_spec(train_mask_noise, "train_mask_noise")
        for spec in (self.mask_noise, self.train_mask_noise):
            if spec is not None:
                from rfmpose.data.noise import build_mask_noise

                try:  # an unknown name or a bad option fails here, not mid-run
                    build_mask_noise(spec)
                except (ValueError, TypeError) as exc:
                    raise UserError(f"data mask noise {spec}: {exc}") from None
        self.train_set = self.val_set = self.test_set = None

    def _frame_split(self, path: Path, kind: str | None, train: bool, cache_dir: Path,
                     detections: str | None = None, mug_meta: Any = None) -> ObjectDataset:
        """The dataset of a split folder of frames: exact crops, or noisy crops when the
        split's mask noise (``train_mask_noise`` for training, else ``mask_noise``) is on."""
        noise = self.train_mask_noise if train else self.mask_noise
        if noise is None:
            cs = build_cropset(path, kind, self.min_points, self.cache_points, detections, mug_meta,
                               cache_dir, self.seed)
            _nonempty(cs, path)
        else:
            if detections:
                raise UserError(f"data.detections={detections} and data.mask_noise: the noise models "
                                "corrupt exact masks; use one or the other")
            from rfmpose.data.windows import build_windowset

            ws = build_windowset(path, kind, self.min_points, target_pixels=2 * self.num_points,
                                 mug_meta=mug_meta, cache_dir=cache_dir)
            if len(ws) == 0:
                raise UserError(f"{path}: no object with at least the minimum number of points")
            cs = NoisyCrops(ws, noise)
        return ObjectDataset(cs, self.num_points, self.augment if train else None, train, self.seed)

    def _eval_loader(self, ds) -> DataLoader:
        return DataLoader(ds, batch_size=self.batch_size, shuffle=False,
                          num_workers=self.num_workers, drop_last=False,
                          persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        """Shuffled per epoch by ``(seed, epoch)``; resumable mid-epoch (rfmpose.training.resume)."""
        from rfmpose.training.resume import EpochShuffleSampler, ResumableDataLoader

        if self.train_set is None:
            self.setup("fit")
        # The run's seed (seed_everything) and data.seed both change the order.
        seed = (self.seed, torch.initial_seed() % 2**32)
        # its own generator: creating an iterator draws worker seeds from it, not from the
        # global RNG (which a resumed run restores only after the iterator exists)
        generator = torch.Generator().manual_seed(seed[0] * 1_000_003 + seed[1])
        return ResumableDataLoader(self.train_set, batch_size=self.batch_size,
                                   sampler=EpochShuffleSampler(len(self.train_set), seed),
                                   generator=generator,
                                   num_workers=self.num_workers, drop_last=False,
                                   persistent_workers=self.num_workers > 0)

    def val_dataloader(self) -> DataLoader:
        if self.val_set is None:
            self.setup("validate")
        return self._eval_loader(self.val_set)

    def test_dataloader(self) -> DataLoader:
        if self.test_set is None:
            self.setup("test")
        return self._eval_loader(self.test_set)


@register("datamodule", "synth")
class SynthDataModule(_ObjectDataModule):
    """The synthetic world (the default), read from ``root``; generated there only if asked.

    Args:
        root: World folder (holds ``world.json``).
        num_points: Points per object sample.
        batch_size: Batch size of every loader.
        num_workers: DataLoader workers.
        augment: Augmentation options (``rfmpose.data.augment.Augment``), training only.
        world: Generator parameters (``rfmpose.data.synth.generate_world``).
        val_split: Split used for validation (the test split: shapes unseen in training).
        test_split: Split that ``rfmpose eval`` scores (``test``; ``test_seen``, new views of
            the training shapes, in a world generated with ``seen_test_scenes``).
        cache_points: Points kept per crop in the crop cache.
        min_points: Instances with fewer points are skipped (and counted).
        seed: Seed of evaluation point sampling (and of the evaluation splits' mask noise).
        mask_noise: Detector and sensor model of the validation and test splits
            (:mod:`rfmpose.data.noise`; name ``none`` or strength 0: the exact masks).
        train_mask_noise: The same for the training split.
        generate: ``prepare_data`` generates the world under a ``root`` without ``world.json``
            (``rfmpose fit`` sets it); otherwise such a ``root`` is a one-line ``UserError``.
    """

    def __init__(self, root: str = "data_cache/synth/default", num_points: int = 512,
                 batch_size: int = 32, num_workers: int = 0, augment: dict | None = None,
                 world: dict | None = None, val_split: str = "test", cache_points: int = 2048,
                 min_points: int = 50, seed: int = 0, test_split: str = "test",
                 mask_noise: Any = None, train_mask_noise: Any = None, generate: bool = False) -> None:
        super().__init__(num_points, batch_size, num_workers, augment, seed, mask_noise, train_mask_noise)
        self.root = Path(str(root))
        self.world = dict(_plain(world) or {})
        self.val_split, self.cache_points, self.min_points = val_split, int(cache_points), int(min_points)
        self.test_split, self.generate = test_split, bool(generate)

    def prepare_data(self) -> None:
        """Generate a missing world if ``generate``; else refuse it (and an unknown version)."""
        from rfmpose.data.synth import generate_world, load_world_info, missing_world

        if (self.root / "world.json").exists():
            load_world_info(self.root)
            return
        if not self.generate:
            raise missing_world(self.root)
        print(f"[rfmpose.data] no synthetic world at {self.root}: generating it there (first use; "
              f"`rfmpose data synth` builds one explicitly)", file=sys.stderr)
        generate_world(self.root, **self.world)

    def _split(self, split: str, train: bool) -> ObjectDataset:
        return self._frame_split(self.root / split, "synth", train, self.root / "cache")

    def setup(self, stage: str | None = None) -> None:
        from rfmpose.data.synth import load_world_info, missing_world

        if not (self.root / "world.json").exists():
            import torch.distributed as dist

            if not self.generate or (dist.is_available() and dist.is_initialized()):
                raise missing_world(self.root)  # never generate on every rank
            self.prepare_data()
        load_world_info(self.root)  # refuses a world of another version
        if stage in (None, "fit") and self.train_set is None:
            self.train_set = self._split("train", True)
        if stage in (None, "fit", "validate") and self.val_set is None:
            self.val_set = self._split(self.val_split, False)
        if stage in (None, "test", "predict") and self.test_set is None:
            self.test_set = self._split(self.test_split, False)


@register("datamodule", "nocs")
class NocsDataModule(_ObjectDataModule):
    """CAMERA25 + REAL275 in the SPD layout under a user's ``root``.

    Args:
        root: Folder holding ``CAMERA/`` and ``Real/`` (and optionally ``obj_models/``).
        num_points: Points per object sample (1024 in the protocol).
        batch_size: Batch size of every loader.
        num_workers: DataLoader workers.
        augment: Augmentation options (``rfmpose.data.augment.Augment``), training only.
        train_splits: Split folders (relative to ``root``) concatenated for training.
        val_split: Split folder for validation.
        test_split: Split folder for testing.
        detections: Folder of Mask R-CNN ``results_*.pkl`` for the test split (None = GT masks).
        mug_meta: SPD's ``mug_meta.pkl`` (None = ``root/obj_models/mug_meta.pkl`` if present) to
            move mug origins back to the bounding-box centre.
        cache_dir: Crop cache (None = ``root/cache``).
        cache_points: Points kept per crop in the crop cache.
        min_points: Instances with fewer points are skipped (and counted).
        seed: Seed of evaluation point sampling (and of the evaluation splits' mask noise).
        mask_noise: Detector and sensor model of the validation and test splits
            (:mod:`rfmpose.data.noise`; name ``none`` or strength 0: the exact masks).
        train_mask_noise: The same for the training splits.
    """

    def __init__(self, root: str = "data/NOCS", num_points: int = 1024, batch_size: int = 32,
                 num_workers: int = 2, augment: dict | None = None,
                 train_splits: tuple[str, ...] | list[str] = ("CAMERA/train", "Real/train"),
                 val_split: str = "Real/test", test_split: str = "Real/test",
                 detections: str | None = None, mug_meta: str | None = None,
                 cache_dir: str | None = None, cache_points: int = 2048, min_points: int = 50,
                 seed: int = 0, mask_noise: Any = None, train_mask_noise: Any = None) -> None:
        super().__init__(num_points, batch_size, num_workers, augment, seed, mask_noise, train_mask_noise)
        self.root = Path(str(root))
        self.train_splits, self.val_split, self.test_split = list(train_splits), val_split, test_split
        self.detections = detections
        mm = mug_meta if mug_meta is not None else self.root / "obj_models" / "mug_meta.pkl"
        self.mug_meta = mm if Path(mm).exists() or mug_meta is not None else None
        self.cache_dir = Path(cache_dir) if cache_dir else self.root / "cache"
        self.cache_points, self.min_points = int(cache_points), int(min_points)

    def _split(self, split: str, train: bool, detections: str | None = None) -> ObjectDataset:
        path = self.root / split
        if not path.is_dir():
            raise UserError(f"NOCS split folder {path} not found; expected data.root to hold "
                            "CAMERA/{train,val} and Real/{train,test} in the SPD layout")
        return self._frame_split(path, None, train, self.cache_dir, detections, self.mug_meta)

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit") and self.train_set is None:
            sets = [self._split(s, True) for s in self.train_splits]
            self.train_set = sets[0] if len(sets) == 1 else ConcatDataset(sets)
        if stage in (None, "fit", "validate") and self.val_set is None:
            self.val_set = self._split(self.val_split, False)
        if stage in (None, "test", "predict") and self.test_set is None:
            self.test_set = self._split(self.test_split, False, self.detections)


class _SplitFolderDataModule(_ObjectDataModule):
    """A data module whose train/val/test sets come from :meth:`_split`, one split folder each."""

    def _split(self, which: str, train: bool) -> ObjectDataset:
        raise NotImplementedError

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit") and self.train_set is None:
            self.train_set = self._split("train", True)
        if stage in (None, "fit", "validate") and self.val_set is None:
            self.val_set = self._split("val", False)
        if stage in (None, "test", "predict") and self.test_set is None:
            self.test_set = self._split("test", False)


@register("datamodule", "omni6dpose")
class Omni6DPoseDataModule(_SplitFolderDataModule):
    """Omni6DPose: SOPE (simulated) for training, ROPE (real) for testing.

    Args:
        root: Folder holding ``SOPE/`` and ``ROPE/`` (and ``Meta/obj_meta.json``).
        num_points: Points per object sample.
        batch_size: Batch size of every loader.
        num_workers: DataLoader workers.
        augment: Augmentation options (``rfmpose.data.augment.Augment``), training only.
        train_split: Training folder, relative to ``root``.
        val_split: Validation folder, relative to ``root``.
        test_split: Test folder, relative to ``root``.
        obj_meta: Object meta file with the symmetry labels (None = ``root/Meta/obj_meta.json``
            and ``root/Meta/real_obj_meta.json``, merged, those that exist).
        cache_dir: Crop cache (None = ``root/cache``).
        cache_points: Points kept per crop in the crop cache.
        min_points: Instances with fewer points are skipped (and counted).
        seed: Seed of evaluation point sampling.
    """

    def __init__(self, root: str = "data/Omni6DPose", num_points: int = 1024,
                 batch_size: int = 32, num_workers: int = 2, augment: dict | None = None,
                 train_split: str = "SOPE", val_split: str = "ROPE", test_split: str = "ROPE",
                 obj_meta: str | None = None, cache_dir: str | None = None,
                 cache_points: int = 2048, min_points: int = 50, seed: int = 0) -> None:
        super().__init__(num_points, batch_size, num_workers, augment, seed)
        self.root = Path(str(root))
        self.splits = {"train": train_split, "val": val_split, "test": test_split}
        self.obj_meta = obj_meta
        self.cache_dir = Path(cache_dir) if cache_dir else self.root / "cache"
        self.cache_points, self.min_points = int(cache_points), int(min_points)

    def _split(self, which: str, train: bool):
        from rfmpose.data.omni6dpose import build_omni_cropset

        meta = self.obj_meta or [self.root / "Meta" / "obj_meta.json",
                                 self.root / "Meta" / "real_obj_meta.json"]
        cs = build_omni_cropset(self.root / self.splits[which], meta, self.min_points,
                                self.cache_points, self.cache_dir, self.seed)
        _nonempty(cs, self.root / self.splits[which])
        return ObjectDataset(cs, self.num_points, self.augment if train else None, train, self.seed)


@register("datamodule", "bop")
class BopDataModule(_SplitFolderDataModule):
    """BOP-layout split folders (``ROOT/SPLIT/SCENE/...``), the objects of a user's map as
    their categories (:mod:`rfmpose.data.bop`).

    Args:
        root: The BOP dataset folder (holds the split folders and ``models/``).
        objects: ``{obj_id: category}`` or ``{obj_id: {category, R}}`` (``R`` rotates model
            coordinates into the category's NOCS frame), or a JSON/YAML file of it.
        models: The ``models_info.json`` (None = ``root/models/models_info.json``).
        num_points: Points per object sample.
        batch_size: Batch size of every loader.
        num_workers: DataLoader workers.
        augment: Augmentation options (``rfmpose.data.augment.Augment``), training only.
        train_split: Training folder, relative to ``root``.
        val_split: Validation folder, relative to ``root``.
        test_split: Test folder, relative to ``root``.
        cache_dir: Crop cache (None = ``root/cache``).
        cache_points: Points kept per crop in the crop cache.
        min_points: Instances with fewer points are skipped (and counted).
        seed: Seed of evaluation point sampling.
    """

    def __init__(self, root: str = "data/bop", objects: Any = None, models: str | None = None,
                 num_points: int = 1024, batch_size: int = 32, num_workers: int = 2,
                 augment: dict | None = None, train_split: str = "train_pbr", val_split: str = "test",
                 test_split: str = "test", cache_dir: str | None = None, cache_points: int = 2048,
                 min_points: int = 50, seed: int = 0) -> None:
        from rfmpose.data.bop import parse_object_map

        super().__init__(num_points, batch_size, num_workers, augment, seed)
        self.root = Path(str(root))
        self.objects = parse_object_map(objects) if objects is not None else None  # a bad map fails here
        self.models = Path(str(models)) if models else self.root / "models" / "models_info.json"
        self.splits = {"train": train_split, "val": val_split, "test": test_split}
        self.cache_dir = Path(cache_dir) if cache_dir else self.root / "cache"
        self.cache_points, self.min_points = int(cache_points), int(min_points)

    def _split(self, which: str, train: bool) -> ObjectDataset:
        from rfmpose.data.bop import build_bop_cropset

        path = self.root / self.splits[which]
        cs = build_bop_cropset(path, self.objects, self.models, self.min_points, self.cache_points,
                               self.cache_dir, self.seed)
        _nonempty(cs, path)
        return ObjectDataset(cs, self.num_points, self.augment if train else None, train, self.seed)


__all__ = ["SynthDataModule", "NocsDataModule", "Omni6DPoseDataModule", "BopDataModule"]
