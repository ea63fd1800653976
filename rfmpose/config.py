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
