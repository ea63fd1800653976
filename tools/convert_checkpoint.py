"""Rewrite a checkpoint that rfmpose refuses (it holds Python objects) as plain data.

rfmpose reads checkpoints with ``torch.load(weights_only=True)`` only, so that no file can run
code when it is loaded. A checkpoint written by another tool, or by hand with OmegaConf configs
or other objects in its hyper-parameters, is therefore refused. This tool unpickles such a file
FULLY, which runs whatever code the file holds: use it only on files you made yourself.

    python tools/convert_checkpoint.py --i-trust-this-file OLD.ckpt NEW.ckpt

The hyper-parameters and the ``rfmpose`` entry become plain dicts, lists and numbers (weights and
optimiser states are kept as they are); NEW is written only if it then loads as data only, and
then loads everywhere rfmpose takes a checkpoint. OLD is left as it is.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

#: The checkpoint entries whose Python objects become plain dicts, lists and numbers.
METADATA = ("hyper_parameters", "rfmpose", "datamodule_hyper_parameters")


def convert(src: Path, dst: Path) -> None:
    """Unpickle ``src`` fully (it may run code) and write its plain-data form to ``dst``."""
    import torch

    from rfmpose.config import to_plain
    from rfmpose.errors import UserError
    from rfmpose.fileio import torch_save
    from rfmpose.inference.checkpoints import read_checkpoint

    ckpt = dict(torch.load(src, map_location="cpu", weights_only=False))  # the step this tool exists for
    # only the metadata: to_plain would turn the optimiser states' integer keys into strings
    for key in METADATA:
        if key in ckpt:
            ckpt[key] = to_plain(ckpt[key])
    buffer = io.BytesIO()
    torch.save(ckpt, buffer)
    buffer.seek(0)
    try:
        torch.load(buffer, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any refusal: NEW would not load either
        raise UserError(f"{src} still holds objects other than plain data after conversion "
                        f"({str(exc).splitlines()[0][:160]}); NEW was not written") from None
    torch_save(ckpt, dst)
    read_checkpoint(dst)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("src", type=Path)
    parser.add_argument("dst", type=Path)
    parser.add_argument("--i-trust-this-file", action="store_true", required=True,
                        help="confirm that SRC is your own file: unpickling it runs any code it holds")
    args = parser.parse_args(argv)
    if args.src.resolve() == args.dst.resolve():
        parser.error("NEW must be another file than OLD")
    from rfmpose.errors import UserError

    try:
        convert(args.src, args.dst)
    except UserError as exc:
        print(f"convert_checkpoint: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
