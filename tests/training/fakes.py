"""A tiny fake data module for training tests: a few rigid objects in random poses.

Each object is a box with a smaller box stuck to one corner side (so no rotation maps it onto
itself and the pose is unique, which makes mean aggregation meaningful). A sample is the
object's surface points in a random rotation and a random translation near (0, 0, 0.6) m,
with the keys of the object-sample contract (docs/developer/contracts.md). Items are
deterministic per split and index.
"""

from __future__ import annotations

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset

from rfmpose.categories import CATEGORIES
from rfmpose.geometry.rotations import random_rotation

#: Non-symmetric categories, so the geodesic rotation error applies.
FAKE_CATEGORIES = (CATEGORIES.index("camera"), CATEGORIES.index("laptop"))


def _box_surface(n: int, size: torch.Tensor, centre: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """``n`` points uniform on the faces of an axis-aligned box (area-weighted faces)."""
    sx, sy, sz = size.tolist()
    areas = torch.tensor([sy * sz, sy * sz, sx * sz, sx * sz, sx * sy, sx * sy])
    face = torch.multinomial(areas, n, replacement=True, generator=g)
    p = (torch.rand(n, 3, generator=g) - 0.5) * size
    axis = face // 2
    sign = (face % 2).float() * 2 - 1
    p[torch.arange(n), axis] = sign * size[axis] / 2
    return p + centre


def make_objects(num_objects: int, num_points: int, seed: int) -> list[dict[str, torch.Tensor]]:
    """Canonical point sets and sizes of ``num_objects`` asymmetric two-box objects."""
    g = torch.Generator().manual_seed(10_000 + seed)
    objects = []
    for i in range(num_objects):
        size = 0.08 + 0.12 * torch.rand(3, generator=g)
        nub = size * 0.35
        nub_centre = torch.tensor([0.5, 0.25, 0.0]) * size + torch.tensor([nub[0] / 2, 0.0, 0.0])
        n_nub = num_points // 4
        pts = torch.cat([_box_surface(num_points - n_nub, size, torch.zeros(3), g),
                         _box_surface(n_nub, nub, nub_centre, g)])
        lo, hi = pts.min(0).values, pts.max(0).values
        pts = pts - (lo + hi) / 2  # origin at the bounding-box centre, as in NOCS
        objects.append({"points": pts, "size": hi - lo, "category": FAKE_CATEGORIES[i % 2]})
    return objects


_SPLIT_SALT = {"train": 0, "val": 1, "test": 2}


class FakePoseDataset(Dataset):
    """Random poses of a few fixed objects."""

    def __init__(self, objects: list[dict[str, torch.Tensor]], length: int, seed: int, split: str,
                 num_points: int) -> None:
        self.objects, self.length, self.seed, self.split = objects, length, seed, split
        self.num_points = num_points

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, idx: int) -> dict:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + idx * 7 + _SPLIT_SALT[self.split])
        obj = self.objects[idx % len(self.objects)]
        rot = random_rotation(generator=g)
        trans = torch.tensor([0.0, 0.0, 0.6]) + 0.05 * torch.randn(3, generator=g)
        pts = obj["points"]
        pick = torch.randperm(pts.shape[0], generator=g)[: self.num_points]
        cam = pts[pick] @ rot.T + trans + 0.001 * torch.randn(self.num_points, 3, generator=g)
        return {
            "points": cam.float(),
            "R": rot.float(),
            "t": trans.float(),
            "size": obj["size"].float(),
            "scale": torch.tensor(float(obj["size"].norm())),
            "category": torch.tensor(obj["category"], dtype=torch.int64),
            "handle_visible": torch.tensor(True),
            "frame_id": f"fake/{self.split}/{idx:05d}",
            "instance_id": torch.tensor(idx % len(self.objects) + 1, dtype=torch.int64),
            "score": torch.tensor(1.0),
        }


class FakeDataModule(L.LightningDataModule):
    """Train/val/test loaders over :class:`FakePoseDataset` (the same objects in every split).

    Args:
        num_points: Points per sample.
        batch_size: Batch size of every loader.
        train_size: Training samples per epoch.
        val_size: Validation (and test) samples.
        num_objects: Distinct objects.
        seed: Seed of the objects and the poses.
    """

    def __init__(self, num_points: int = 128, batch_size: int = 8, train_size: int = 64,
                 val_size: int = 16, num_objects: int = 3, seed: int = 0) -> None:
        super().__init__()
        self.num_points, self.batch_size = num_points, batch_size
        self.objects = make_objects(num_objects, max(num_points, 256), seed)
        self.train = FakePoseDataset(self.objects, train_size, seed, "train", num_points)
        self.val = FakePoseDataset(self.objects, val_size, seed + 1, "val", num_points)

    def train_dataloader(self) -> DataLoader:
        return DataLoader(self.train, batch_size=self.batch_size, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(self.val, batch_size=self.batch_size)

    def test_dataloader(self) -> DataLoader:
        return DataLoader(self.val, batch_size=self.batch_size)
