"""Data throughput on this machine: scenes/s rendered and object crops/s loaded.

    python tools/bench_data.py                     # render bench + a small world for loading
    python tools/bench_data.py --root WORLD        # also load (crop + cached loader) WORLD/train

Prints the machine, frames/s and scenes/s of rendering + writing, crops/s of cropping from the
images (first read, building the cache) and of the cached DataLoader (what training sees).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def machine() -> str:
    import torch

    from rfmpose.machine import cpu_model

    cpu = cpu_model()
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return (f"{cpu}, {n} usable cores, torch {torch.__version__} ({torch.get_num_threads()} "
            f"threads), python {platform.python_version()}")


def bench_render(scenes: int, views: int, tmp: Path) -> None:
    from rfmpose.data.meshes import make_shape_set
    from rfmpose.data.render import sample_camera
    from rfmpose.data.synth import build_scene, write_frame

    shapes = make_shape_set(0, "train", 4)
    rng = np.random.default_rng(0)
    build_scene(rng, shapes).raycaster()  # warm-up (Open3D import and first BVH)
    t0 = time.perf_counter()
    for k in range(scenes):
        scene = build_scene(rng, shapes)
        folder = tmp / f"scene_{k}"
        folder.mkdir(parents=True)
        for i in range(views):
            write_frame(folder, i, scene, *sample_camera(rng), rng, color=False)
    dt = time.perf_counter() - t0
    print(f"render+write: {scenes} scenes × {views} views in {dt:.2f} s: "
          f"{scenes / dt:.2f} scenes/s, {scenes * views / dt:.2f} frames/s (640×480, no colour)")


def bench_load(split: Path, num_points: int, batch_size: int, workers: int, tmp: Path) -> None:
    from torch.utils.data import DataLoader

    from rfmpose.data.crops import build_cropset
    from rfmpose.data.dataset import ObjectDataset

    t0 = time.perf_counter()
    cs = build_cropset(split, min_points=50, cache_dir=tmp / "cache", progress=False)
    dt = time.perf_counter() - t0
    print(f"crop from images: {len(cs)} crops from {cs.frames} frames in {dt:.2f} s: "
          f"{len(cs) / dt:.0f} crops/s, {cs.frames / dt:.1f} frames/s")
    t0 = time.perf_counter()
    cs = build_cropset(split, min_points=50, cache_dir=tmp / "cache", progress=False, verbose=False)
    print(f"cache load: {time.perf_counter() - t0:.3f} s")
    ds = ObjectDataset(cs, num_points, train=True)
    loader = DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=workers)
    n, t0 = 0, time.perf_counter()
    for _ in range(2):
        for batch in loader:
            n += len(batch["points"])
    dt = time.perf_counter() - t0
    print(f"cached loader: {n} samples of {num_points} points (batch {batch_size}, "
          f"{workers} workers) in {dt:.2f} s: {n / dt:.0f} crops/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", help="a generated world (default: a small one made here)")
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--num-points", type=int, default=512)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=0)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        bench_render(args.scenes, args.views, tmp / "render")
        root = Path(args.root) if args.root else None
        if root is None:
            from rfmpose.data.synth import generate_world

            root = generate_world(tmp / "world", train_scenes=8, test_scenes=0, seq_count=0,
                                  frames_per_scene=4, train_shapes=4, test_shapes=1, progress=False)
        bench_load(root / "train", args.num_points, args.batch_size, args.workers, tmp)


if __name__ == "__main__":
    main()
