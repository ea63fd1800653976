"""Export a trained checkpoint for inference: weights, hyper-parameters and the rfmpose tag only.

Drops the optimiser states, schedulers and loop state that training needs (about half of a
training checkpoint), so that the file is small enough to ship:

    python tools/export_model.py RUN/checkpoints/last.ckpt rfmpose/assets/default_model.ckpt

The exported file loads with ``rfmpose eval ckpt=...``, ``load_pose_model`` and
``PoseEstimator.from_checkpoint(...)`` like the original, with ``weights_only=True``.
"""

from __future__ import annotations

import argparse
import os
import sys

KEEP = ("state_dict", "hyper_parameters", "rfmpose", "pytorch-lightning_version", "epoch", "global_step")


def export(src: str, dst: str, extra: dict | None = None) -> int:
    """Write the inference part of ``src`` to ``dst`` (atomically); returns the file size."""
    from pathlib import Path

    from rfmpose.fileio import torch_save
    from rfmpose.inference.checkpoints import read_checkpoint

    ckpt = read_checkpoint(Path(src))
    out = {k: ckpt[k] for k in KEEP if k in ckpt}
    if extra:
        out["rfmpose"] = {**out["rfmpose"], **extra}
    torch_save(out, dst)
    return os.path.getsize(dst)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("src")
    parser.add_argument("dst")
    args = parser.parse_args(argv)
    size = export(args.src, args.dst)
    print(f"{args.dst}: {size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
