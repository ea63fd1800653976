"""Models by name: ``ckpt=bundled`` wherever a checkpoint is taken.

A named model is a registered ``named_model`` factory returning the path of its checkpoint
file, so a plugin can ship models of its own (entry-point group ``rfmpose.named_models``)::

    @register("named_model", "my_mugs")
    def my_mugs() -> Path:
        return Path(__file__).parent / "assets" / "my_mugs.ckpt"

:func:`checkpoint_path` turns what a user passed (a path or a name) into the file to read: an
existing file wins, then a registered name, else the text as a path (which the loader then
reports as missing, listing the names).
"""

from __future__ import annotations

from pathlib import Path

from rfmpose.registry import register

#: The bundled default model (``rfmpose/assets/MODEL_CARD.md``).
BUNDLED_MODEL = Path(__file__).resolve().parent.parent / "assets" / "default_model.ckpt"


@register("named_model", "bundled", aliases=("default",))
def bundled() -> Path:
    """The bundled default model, installed with the package (its model card: docs/results.md)."""
    return BUNDLED_MODEL


def checkpoint_path(value: str | Path) -> Path:
    """The checkpoint file that ``value`` (a path or a model name) names."""
    from rfmpose import registry

    path = Path(str(value)).expanduser()
    text = str(value).strip()
    if path.exists() or "/" in text or text.endswith(".ckpt") or not text:
        return path
    try:
        return Path(registry.build("named_model", text))
    except registry.RegistryError:
        return path


def model_names() -> list[str]:
    """Every registered model name."""
    from rfmpose import registry

    return registry.names("named_model")
