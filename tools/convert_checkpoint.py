"""Rewrite a checkpoint that rfmpose refuses (it holds Python objects) as plain data.

rfmpose reads checkpoints with ``torch.load(weights_only=True)`` only, so that no file can run
code when it is loaded. A checkpoint written by another tool, or by hand with OmegaConf configs
or other objects in its hyper-parameters, is therefore refused. This tool unpickles such a file
FULLY, which runs whatever code the file holds: use it only on files you made yourself.

    python tools/convert_checkpoint.py --i-trust-this-file OLD.ckpt NEW.ckpt

The hyper-parameters and the ``rfmpose`` entry become plain dicts, lists and numbers; the new
file loads everywhere rfmpose takes a checkpoint. OLD is left as it is.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def convert(src: Path, dst: Path) -> None:
    """Unpickle ``src`` fully (it may run code) and write its plain-data form to ``dst``."""
    import torch

    from rfmpose.config import to_plain
    from rfmpose.fileio import torch_save
    from rfmpose.inference.loading import read_checkpoint

    ckpt = torch.load(src, map_location="cpu", weights_only=False)  # the step this tool exists for
    plain = {key: value if key == "state_dict" else to_plain(value) for key, value in dict(ckpt).items()}
    torch_save(plain, dst)
    read_checkpoint(dst)  # the result must load as data only


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("src", type=Path)
    parser.add_argument("dst", type=Path)
    parser.add_argument("--i-trust-this-file", action="store_true", required=True,
                        help="confirm that SRC is your own file: unpickling it runs any code it holds")
    args = parser.parse_args(argv)
    if args.src.resolve() == args.dst.resolve():
        parser.error("NEW must be another file than OLD")
    convert(args.src, args.dst)
    print(f"wrote {args.dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
