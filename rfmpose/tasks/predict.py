"""``rfmpose predict``: poses of point clouds read from files (the Python API of issue 8)."""

from __future__ import annotations

from rfmpose.errors import UserError


def run(cfg) -> int:
    """Estimate poses for ``cfg.predict.input``.

    Raises:
        UserError: Prediction from files is not part of this release yet; the message says so.
    """
    raise UserError(
        "prediction from files is not available in this release yet; use `rfmpose eval "
        "ckpt=PATH` on a data set"
    )
