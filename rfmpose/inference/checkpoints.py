"""Checkpoint files: read as data only, and turned into the model inference runs.

:func:`read_checkpoint` is the one reader of checkpoint files (``torch.load`` with
``weights_only=True``); :func:`load_pose_model` returns a checkpoint's
:class:`~rfmpose.models.pose_model.PoseModel` with the weights inference uses, through
:mod:`rfmpose.inference.migration` for files of older layouts.
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from rfmpose.errors import UserError
from rfmpose.inference.migration import inference_state, model_spec

#: The built-in stages a checkpoint can come from (a plugin's recipe adds its own: :func:`known_stage`).
STAGES = ("fm", "ppo", "scorer")


def known_stage(stage: Any) -> bool:
    """Whether ``stage`` is a built-in stage or the name of a registered recipe (a plugin's)."""
    if stage in STAGES:
        return True
    if not isinstance(stage, str):
        return False
    from rfmpose.registry import names

    return stage in names("recipe")

#: What a checkpoint option accepts, for messages.
EXPECTED = ("a .ckpt file written by `rfmpose fit`, a model name (ckpt=bundled) or ckpt=baseline:NAME "
            "(e.g. baseline:centroid)")


def _refusal(path: Path, exc: Exception) -> UserError:
    """The one-line error of a file that ``torch.load(weights_only=True)`` will not read."""
    text = str(exc)
    found = re.search(r"GLOBAL ([\w.]+)", text) if isinstance(exc, pickle.UnpicklingError) else None
    if found:  # a readable pickle that names a Python object: refused, never unpickled
        return UserError(
            f"checkpoint {path} holds Python objects that are not plain data (it refers to {found.group(1)}); "
            "rfmpose reads checkpoints as data only, so that no file can run code. A checkpoint of your own from "
            "another tool can be converted once with `python tools/convert_checkpoint.py --i-trust-this-file "
            "OLD NEW` (docs/reliability.md, security)")
    unpickler = re.search(r"WeightsUnpickler error:\s*(\S[^\n]*)", text)  # the reason inside torch's long text
    reason = unpickler.group(1) if unpickler else (text.strip().splitlines() or [type(exc).__name__])[0]
    return UserError(f"checkpoint {path} cannot be read ({type(exc).__name__}: {reason[:200]}); expected {EXPECTED}")


def read_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint dict, read as data only.

    ``torch.load(weights_only=True)`` with torch's allowlist (tensors, containers, numbers,
    strings) and nothing added: everything rfmpose writes is plain data, so a file holding any
    other Python object (a pickle payload that would run code) is refused, never unpickled.

    Raises:
        UserError: Missing, not a file, unreadable, corrupt, holding objects other than plain
            data, or not an rfmpose checkpoint.
    """
    if not path.exists():
        raise UserError(f"checkpoint {path} does not exist; expected {EXPECTED}")
    if not path.is_file():
        raise UserError(f"checkpoint {path} is not a file; expected {EXPECTED}")
    if path.stat().st_size == 0:
        raise UserError(f"checkpoint {path} is empty (0 bytes); expected {EXPECTED}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except PermissionError:
        raise UserError(f"checkpoint {path} is not readable (permission denied)") from None
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        raise _refusal(path, exc) from None
    if not isinstance(ckpt, Mapping) or not isinstance(ckpt.get("rfmpose"), Mapping):
        raise UserError(
            f"checkpoint {path} is not an rfmpose checkpoint (no 'rfmpose' entry with the "
            f"stage); expected {EXPECTED}"
        )
    return dict(ckpt)


def checkpoint_num_points(ckpt: Mapping[str, Any]) -> int | None:
    """Points per object a checkpoint's model was trained with, if the checkpoint stores it
    (in ``ckpt["rfmpose"]``, the hyper-parameters, their ``data`` or Lightning's
    ``datamodule_hyper_parameters``)."""
    hp = ckpt.get("hyper_parameters")
    places = [ckpt.get("rfmpose"), hp, hp.get("data") if isinstance(hp, Mapping) else None,
              ckpt.get("datamodule_hyper_parameters")]
    for place in places:
        if isinstance(place, Mapping) and place.get("num_points") is not None:
            try:
                n = int(place["num_points"])
            except (TypeError, ValueError):
                continue
            if n > 0:
                return n
    return None


def load_pose_model(path: str | Path, device: Any = "cpu", expect_stage: str | None = None,
                    option: str = "checkpoint") -> tuple[Any, dict[str, Any]]:
    """The model of a checkpoint, in eval mode on ``device``, and what the checkpoint says of it.

    Args:
        path: The ``.ckpt`` file, or a model name (``bundled``; :mod:`rfmpose.inference.named_models`).
        device: Torch device of the model.
        expect_stage: Refuse a checkpoint of another stage (``fm``: ``init_from``; a ``scorer``
            checkpoint without a critic counts as ``fm``, its flow being stage 1's, and comes
            without its scorer).
        option: The setting that named the file, for messages (``init_from``, ``ckpt``).

    Returns:
        ``(model, {"stage", "num_points", "path"})``; the model's ``confidence`` is the
        checkpoint's calibration (``rfmpose calibrate``), when it has one and ``expect_stage`` is None.

    Raises:
        UserError: Missing, unreadable, foreign or other-stage file, or weights that do not fit
            the model the file describes.
    """
    from rfmpose.models.pose_model import PoseModel
    from rfmpose.registry import RegistryError

    from rfmpose.inference.named_models import checkpoint_path

    path = checkpoint_path(path)
    ckpt = read_checkpoint(path)
    stage = ckpt["rfmpose"].get("stage")
    who = f"checkpoint {path}" if option == "checkpoint" else f"{option}={path}"
    if not known_stage(stage):
        raise UserError(f"{who}: expected a stage {', '.join(STAGES[:-1])} or {STAGES[-1]} checkpoint, got stage {stage!r}")
    try:
        spec = model_spec(ckpt)
        flow_of_stage_one = expect_stage == "fm" and stage == "scorer" and not spec.get("critic")
        if expect_stage and stage != expect_stage and not flow_of_stage_one:
            raise UserError(f"{who}: expected a stage={expect_stage} checkpoint, got stage {stage!r}")
        if flow_of_stage_one:
            spec.pop("scorer", None)
        with torch.random.fork_rng(devices=[]):  # loading leaves the caller's random stream alone
            model = PoseModel(**spec)
        state = inference_state(ckpt, spec)
        if flow_of_stage_one:
            state = {key: value for key, value in state.items() if not key.startswith("scorer.")}
    except KeyError as exc:
        raise UserError(f"{who}: holds no {exc.args[0]!r}; expected {EXPECTED}") from None
    except (TypeError, ValueError, AttributeError, RegistryError) as exc:
        raise UserError(f"{who}: its model cannot be built ({type(exc).__name__}: {exc}); "
                        f"expected {EXPECTED}") from None
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0][:200]
        raise UserError(f"{who}: its weights do not fit its own model ({first}); expected {EXPECTED}") from None
    calibration = ckpt["rfmpose"].get("confidence")
    if calibration is not None and expect_stage is None:  # a calibration belongs to the model as it is
        from rfmpose.inference.confidence import Calibrator

        model.confidence = Calibrator.from_dict(calibration, source=who)
    model.eval().to(device)
    return model, {"stage": stage, "num_points": checkpoint_num_points(ckpt), "path": str(path)}
