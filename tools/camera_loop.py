"""A robot's camera loop through the streaming API (``rfmpose.Tracker``): frames one at a time.

    python tools/camera_loop.py --folder RECORDING [--intrinsics fx,fy,cx,cy] [--ckpt bundled] [--frames N]
    python tools/camera_loop.py --realsense --segmenter my_package.segment:masks [--frames N]

``--folder``: a recorded RGB-D folder (``NNNN_depth.png`` in millimetres, ``NNNN_mask.png``, the
instance ids your segmenter gave, and ``NNNN_meta.txt`` naming each id's category as ``inst_id
class_id name``), read frame by frame as a live camera would deliver it. The camera is
``--intrinsics``, else the folder's ``intrinsics.json`` / ``.txt``, else a frame's own
``NNNN_intrinsics.*``.

``--realsense``: the same loop on a live Intel RealSense camera through Open3D's reader
(``open3d.t.io.RealSenseSensor``, in Open3D builds with RealSense support; imported only then).
Masks come from ``--segmenter MODULE:FUNCTION``, your segmenter: called with the colour image
``(H, W, 3)`` uint8 and the depth ``(H, W)`` uint16 (mm), it returns ``(instance_map (H, W) int,
{instance_id: category})``. An Azure Kinect is the same loop with
``open3d.io.AzureKinectSensor``.

Prints one line per frame and instance: state, confidence, rotation (as a 3×3 row-major list)
and translation in metres, and at the end the network frame rate.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Any, Callable, Iterator


def recorded_frames(folder: Path, intrinsics: str | None) -> Iterator[tuple[Any, Any, dict[int, str], Any]]:
    """``(depth_mm, instance_map, categories, camera)`` per frame of a recorded folder, in order."""
    from rfmpose.categories import CATEGORIES
    from rfmpose.data.camera import parse_intrinsics
    from rfmpose.data.readers import read_depth, read_mask, read_meta
    from rfmpose.data.sequences import FrameSource

    source = FrameSource(folder, intrinsics=parse_intrinsics(intrinsics) if intrinsics else None)
    for prefix in source.prefixes:
        meta = read_meta(f"{prefix}_meta.txt")
        categories = {inst: CATEGORIES[cls - 1] for inst, cls, _ in meta if 1 <= cls <= len(CATEGORIES)}
        yield (read_depth(f"{prefix}_depth.png"), read_mask(f"{prefix}_mask.png"), categories,
               source.frame_intrinsics(prefix))


def realsense_frames(segmenter: Callable[..., Any]) -> Iterator[tuple[Any, Any, dict[int, str], Any]]:
    """The same from a live RealSense camera (Open3D's reader) and the user's segmenter."""
    import numpy as np

    try:
        import open3d as o3d
        sensor = o3d.t.io.RealSenseSensor()
    except (ImportError, AttributeError) as exc:
        raise SystemExit(f"--realsense needs Open3D built with RealSense support ({exc})") from None
    sensor.init_sensor(o3d.t.io.RealSenseSensorConfig(), 0)
    sensor.start_capture()
    metadata = sensor.get_metadata()
    K = np.asarray(metadata.intrinsics.intrinsic_matrix)
    scale_mm = 1000.0 / float(metadata.depth_scale)  # Open3D's depth_scale: depth units per metre
    try:
        while True:
            frame = sensor.capture_frame(True, True)
            color, depth = np.asarray(frame.color), np.asarray(frame.depth)[..., 0]
            instance_map, categories = segmenter(color, (depth * scale_mm).astype(np.uint16))
            yield (depth * scale_mm).astype(np.uint16), instance_map, categories, K
    finally:
        sensor.stop_capture()


def _load_segmenter(spec: str) -> Callable[..., Any]:
    module, _, name = spec.partition(":")
    if not name:
        raise SystemExit(f"--segmenter {spec!r}: expected MODULE:FUNCTION")
    return getattr(importlib.import_module(module), name)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--folder", type=Path, help="a recorded folder of NNNN_depth.png, _mask.png, _meta.txt")
    source.add_argument("--realsense", action="store_true", help="a live RealSense camera (Open3D)")
    parser.add_argument("--segmenter", help="MODULE:FUNCTION giving (instance_map, {id: category}) (--realsense)")
    parser.add_argument("--intrinsics", help="fx,fy,cx,cy or a file (--folder)")
    parser.add_argument("--ckpt", default=None, help="a checkpoint or model name (default: the bundled model)")
    parser.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    args = parser.parse_args(argv)

    import torch

    from rfmpose import Tracker
    from rfmpose.errors import UserError

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        if args.realsense:
            if not args.segmenter:
                parser.error("--realsense needs --segmenter MODULE:FUNCTION (your segmenter)")
            frames = realsense_frames(_load_segmenter(args.segmenter))
        else:
            frames = recorded_frames(args.folder, args.intrinsics)
        tracker = Tracker.from_checkpoint(args.ckpt)
        for i, (depth, instance_map, categories, camera) in enumerate(frames):
            if args.frames is not None and i >= args.frames:
                break
            for obj in tracker.update(depth, instance_map, categories, camera, depth_unit="mm").values():
                conf = "-" if obj.confidence is None else f"{obj.confidence:.2f}"
                print(f"frame {obj.frame} id {obj.instance_id} {obj.category:<6} {obj.state:<13} confidence {conf} "
                      f"R {obj.R.round(4).ravel().tolist()} t {obj.t.round(4).tolist()}")
    except UserError as exc:  # InputError too
        print(f"camera_loop: error: {exc}", file=sys.stderr)
        return 2
    print(f"{tracker.frames} frames, {tracker.fps:.1f} FPS (networks)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
