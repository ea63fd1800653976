"""Small helpers shared by everything that reads composed configs."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def to_plain(value: Any) -> Any:
    """OmegaConf containers (resolved), mappings and sequences as plain dicts and lists.

    Component specs and hyper-parameters go through this before they are stored, so that
    checkpoints pickle only builtin types and load with ``weights_only=True``.
    """
    from omegaconf import DictConfig, ListConfig, OmegaConf

    if isinstance(value, (DictConfig, ListConfig)):
        return OmegaConf.to_container(value, resolve=True)
    if isinstance(value, Mapping):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    return value


def int_setting(name: str, value: Any, minimum: int = 1) -> int:
    """``value`` as an int ``>= minimum``, or a one-line UserError naming the setting."""
    from rfmpose.errors import UserError

    try:
        number = int(value)
        exact = not isinstance(value, bool) and float(value) == number
    except (TypeError, ValueError, OverflowError):
        exact = False
    if not exact or number < minimum:
        raise UserError(f"{name}={value!r}; expected an integer >= {minimum}")
    return number


def fraction_setting(name: str, value: Any) -> float:
    """``value`` as a float in (0, 1], or a one-line UserError naming the setting."""
    from rfmpose.errors import UserError

    try:
        ratio = float(value)
        ok = 0.0 < ratio <= 1.0 and not isinstance(value, bool)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise UserError(f"{name}={value!r}; expected a fraction in (0, 1]")
    return ratio
