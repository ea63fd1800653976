"""Object samples (``docs/developer/contracts.md``) and the torch dataset of them over a crop set,
or over instance windows corrupted on the fly by a detector and sensor model."""

from __future__ import annotations

from typing import Any

import numpy as np

from rfmpose.data.crops import BOX_KEYS, FIELD_KEYS, CropSet


def sample_points(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of ``points``: without replacement when there are enough, with otherwise."""
    idx = rng.choice(len(points), n, replace=len(points) < n)
    return points[idx]


def to_sample(crop: dict[str, Any], points: np.ndarray) -> dict[str, Any]:
    """The contract's object-sample dict (torch tensors) from crop fields and sampled points."""
    import torch

    return {
        "points": torch.as_tensor(np.ascontiguousarray(points, np.float32)),
        "R": torch.as_tensor(np.asarray(crop["R"], np.float32)),
        "t": torch.as_tensor(np.asarray(crop["t"], np.float32)),
        "size": torch.as_tensor(np.asarray(crop["size"], np.float32)),
        "scale": torch.tensor(float(crop["scale"]), dtype=torch.float32),
        "category": torch.tensor(int(crop["category"]), dtype=torch.int64),
        "handle_visible": torch.tensor(bool(crop["handle_visible"])),
        "frame_id": str(crop["frame_id"]),
        "instance_id": torch.tensor(int(crop["instance_id"]), dtype=torch.int64),
        "score": torch.tensor(float(crop["score"]), dtype=torch.float32),
        **{k: torch.as_tensor(np.asarray(crop[k], np.int64)) for k in BOX_KEYS if k in crop},
    }


class NoisyCrops:
    """Object clouds made on the fly: each instance's window corrupted by a mask-noise model
    (:mod:`rfmpose.data.noise`), then back-projected.

    A corrupted mask with fewer than ``min_points`` valid pixels (a tiny object eroded away)
    gives the exact mask's cloud instead.

    Args:
        windows: The instance windows of a split (:class:`~rfmpose.data.windows.WindowSet`).
        noise: The mask-noise model or its spec.
        min_points: Fewest points of a corrupted cloud.
    """

    def __init__(self, windows: Any, noise: Any, min_points: int = 16) -> None:
        from rfmpose.data.noise import build_mask_noise

        self.windows, self.noise, self.min_points = windows, build_mask_noise(noise), int(min_points)
        self.fields = windows.fields

    def __len__(self) -> int:
        return len(self.windows)

    def cloud(self, i: int, rng: np.random.Generator) -> np.ndarray:
        """The ``(n, 3)`` cloud of instance ``i`` as the detector and sensor give it."""
        window = self.windows.window(i)
        depth, mask = self.noise.corrupt(window, rng)
        points = window.points(depth, mask)
        return points if len(points) >= self.min_points else window.points(window.depth, window.mask)


class ObjectDataset:
    """A torch ``Dataset`` of object samples over a :class:`CropSet` or :class:`NoisyCrops`.

    Args:
        crops: The crop set, or the noisy crops.
        num_points: Points per sample.
        augment (Callable | None): A callable on sample dicts (training only), or None.
        train: Random point sampling each access when True; a fixed sample per index otherwise.
        seed: Seed of the evaluation sampling.
    """

    def __init__(self, crops: CropSet, num_points: int = 1024, augment=None, train: bool = False,
                 seed: int = 0) -> None:
        self.crops, self.num_points, self.augment = crops, int(num_points), augment
        self.train, self.seed = train, seed

    def __len__(self) -> int:
        return len(self.crops)

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        if self.train:
            rng = np.random.default_rng(int(torch.randint(0, 2**62, ()).item()))
        else:
            rng = np.random.default_rng([self.seed, i])
        f = self.crops.fields
        crop = {k: f[k][i] for k in (*FIELD_KEYS, *BOX_KEYS, "frame_id") if k in f}
        cloud = self.crops.cloud(i, rng) if isinstance(self.crops, NoisyCrops) else self.crops.cloud(i)
        sample = to_sample(crop, sample_points(cloud, self.num_points, rng))
        for k in f:  # reader-specific extras (e.g. Omni6DPose symmetry labels) pass through
            if k not in FIELD_KEYS and k not in (*BOX_KEYS, "frame_id", "model"):
                sample[k] = str(f[k][i])
        if self.augment is not None and self.train:
            sample = self.augment(sample)
        return sample
