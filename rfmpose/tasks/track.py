"""``rfmpose track --seq PATH``: per-frame pose tracking (the streaming callback of issue 7)."""

from __future__ import annotations

from rfmpose.errors import UserError


def run(cfg) -> int:
    """Track every instance of ``cfg.track.seq``.

    Raises:
        UserError: Tracking is not part of this release yet; the message says so.
    """
    raise UserError(
        "tracking is not available in this release yet (planned: the streaming tracking "
        "callback); use `rfmpose eval` for single-frame estimates"
    )
