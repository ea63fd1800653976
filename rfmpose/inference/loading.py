"""Models and estimators from checkpoint files (either stage, any rfmpose version).

:func:`load_pose_model` reads a checkpoint once and returns its
:class:`~rfmpose.models.pose_model.PoseModel` with the weights inference uses (stage 1: the
moving average); :func:`load_estimator` wraps it in a :class:`rfmpose.PoseEstimator` with the
inference settings of a composed config, or builds a registered baseline (``baseline:NAME``).
Checkpoints written before the model/recipe split (no ``model`` spec in ``checkpoint["rfmpose"]``)
are read through :func:`model_spec` and :func:`inference_state`.
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from rfmpose.config import fraction_setting, int_setting
from rfmpose.config import to_plain as _plain
from rfmpose.errors import UserError

BASELINE_PREFIX = "baseline:"

#: The stages a checkpoint can come from.
STAGES = ("fm", "ppo", "scorer")

_EXPECTED = ("a .ckpt file written by `rfmpose fit`, a model name (ckpt=bundled) or ckpt=baseline:NAME "
             "(e.g. baseline:centroid)")


def sampling_options(cfg: Any) -> tuple[int, int, dict[str, Any]]:
    """K, H and the inference options (ranker, aggregator, cloud filter, keep ratio, refinement) of a composed config.

    Raises:
        UserError: ``sampling.num_candidates`` or ``sampling.steps`` not an integer >= 1, or
            ``sampling.keep_ratio`` not a fraction in (0, 1].
    """
    sampling = (cfg.get("sampling") if cfg is not None else None) or {}
    options = {
        "keep_ratio": sampling.get("keep_ratio"),
        "ranker": _plain(cfg.get("ranker")) if cfg is not None else None,
        "aggregator": _plain(cfg.get("aggregator")) if cfg is not None else None,
        "cloud_filter": _plain(cfg.get("cloud_filter")) if cfg is not None else None,
        "backend": cfg.get("backend") if cfg is not None else None,
        "precision": cfg.get("precision") if cfg is not None else None,
    }
    k = int_setting("sampling.num_candidates", sampling.get("num_candidates", 50))
    h = int_setting("sampling.steps", sampling.get("steps", 20))
    if options["keep_ratio"] is not None:
        options["keep_ratio"] = fraction_setting("sampling.keep_ratio", options["keep_ratio"])
    from rfmpose.inference.refinement import Refinement

    options = {key: value for key, value in options.items() if value is not None}
    return k, h, {**options, "refine": Refinement.from_sampling(sampling)}


def _build_baseline(name: str) -> Any:
    from rfmpose import registry

    try:
        est = registry.build("estimator", name)
    except registry.RegistryError as exc:
        raise UserError(f"ckpt={BASELINE_PREFIX}{name}: {exc}") from None
    if not callable(getattr(est, "estimate_samples", None)):
        raise UserError(f"ckpt={BASELINE_PREFIX}{name}: the estimator has no estimate_samples(batch) method "
                        "(the estimator interface's method, called estimate(batch) before rfmpose's model/recipe "
                        "split); see docs/developer/contracts.md")
    if not getattr(est, "name", None):
        est.name = f"baseline: {name}"
    return est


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
    return UserError(f"checkpoint {path} cannot be read ({type(exc).__name__}: {reason[:200]}); expected {_EXPECTED}")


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
        raise UserError(f"checkpoint {path} does not exist; expected {_EXPECTED}")
    if not path.is_file():
        raise UserError(f"checkpoint {path} is not a file; expected {_EXPECTED}")
    if path.stat().st_size == 0:
        raise UserError(f"checkpoint {path} is empty (0 bytes); expected {_EXPECTED}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except PermissionError:
        raise UserError(f"checkpoint {path} is not readable (permission denied)") from None
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        raise _refusal(path, exc) from None
    if not isinstance(ckpt, Mapping) or not isinstance(ckpt.get("rfmpose"), Mapping):
        raise UserError(
            f"checkpoint {path} is not an rfmpose checkpoint (no 'rfmpose' entry with the "
            f"stage); expected {_EXPECTED}"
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


def legacy_ppo_settings(hp: Mapping[str, Any]) -> dict[str, Any]:
    """The ``ppo`` settings of a stage-2 checkpoint's hyper-parameters (nested since the
    model/recipe split; flat before, where a missing ``critic_points`` meant the paper's critic
    and a missing ``actor_optimizer`` Adam)."""
    if isinstance(hp.get("ppo"), Mapping):
        return dict(hp["ppo"])
    return {"critic_points": 0, "actor_optimizer": "adam", **hp}


def model_spec(ckpt: Mapping[str, Any]) -> dict[str, Any]:
    """The :class:`~rfmpose.models.pose_model.PoseModel` spec of a checkpoint.

    Checkpoints from before the model/recipe split store flat hyper-parameters (stage 2 nests
    stage 1's under ``fm``); their critic (``critic_points``, absent before the point-reading
    critic: the paper's critic) and frozen size encoder (``train_encoder``) follow from them.
    """
    meta, hp = ckpt["rfmpose"], ckpt.get("hyper_parameters") or {}
    for place in (meta, hp):
        if isinstance(place.get("model"), Mapping):
            return dict(place["model"])
    stage = meta.get("stage")
    flat = hp["fm"] if stage == "ppo" and isinstance(hp.get("fm"), Mapping) else hp
    spec = {"encoder": flat.get("encoder", "pointnet"), "pose": flat.get("pose", "rot6d"),
            "velocity": flat.get("velocity"), "size_head": flat.get("size_head"),
            "integrator": flat.get("integrator", "euler")}
    if stage == "ppo":
        spec.update(integrator="euler", critic={"hidden_dim": int(hp.get("critic_hidden_dim", 256)),
                                                "num_points": int(hp.get("critic_points", 0))},
                    size_encoder=bool(hp.get("train_encoder")) and spec["size_head"] is not None)
    return spec


def upgrade_ppo_state(state: Mapping[str, Any], for_inference: bool, size_encoder: bool = False) -> dict[str, Any]:
    """A stage-2 state dict in today's layout (``net.*`` holds the critic and size encoder).

    Before the model/recipe split the critic was ``critic.*``, the frozen stage-1 network
    ``reference.*`` (its encoder fed the size head under ``train_encoder``) and an optional
    moving average of the policy ``policy_ema.*``, which inference ran.
    """
    if not any(key.startswith("critic.") for key in state):
        return dict(state)
    policy = "policy_ema." if for_inference and any(k.startswith("policy_ema.") for k in state) else "net."
    out: dict[str, Any] = {}
    for key, value in state.items():
        if key.startswith(policy):
            out["net." + key[len(policy):]] = value
        elif key.startswith("critic."):
            out["net." + key] = value
        elif size_encoder and key.startswith("reference.encoder."):
            out["net.size_encoder." + key[len("reference.encoder."):]] = value
        elif key == "updates":
            out[key] = value
    return out


def inference_state(ckpt: Mapping[str, Any], spec: Mapping[str, Any]) -> dict[str, Any]:
    """The :class:`~rfmpose.models.pose_model.PoseModel` state dict inference uses: stage 1's
    moving average (``ema_net``, unless it was switched off), stage 2's policy and critic, the
    ``scorer`` stage's whole model (``net``)."""
    state, hp = ckpt["state_dict"], ckpt.get("hyper_parameters") or {}
    if ckpt["rfmpose"].get("stage") == "scorer":
        prefix = "net."
    elif ckpt["rfmpose"].get("stage") == "ppo":
        state = upgrade_ppo_state(state, for_inference=True, size_encoder=bool(spec.get("size_encoder")))
        prefix = "net."
    else:
        ema_decay = (hp.get("optim") or {}).get("ema_decay", hp.get("ema_decay", 0.999))
        has_ema = any(key.startswith("ema_net.") for key in state)
        prefix = "ema_net." if has_ema and float(ema_decay) > 0 else "net."
    return {key[len(prefix):]: value for key, value in state.items() if key.startswith(prefix)}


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
        ``(model, {"stage", "num_points", "path"})``.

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
    if stage not in STAGES:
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
        raise UserError(f"{who}: holds no {exc.args[0]!r}; expected {_EXPECTED}") from None
    except (TypeError, ValueError, AttributeError, RegistryError) as exc:
        raise UserError(f"{who}: its model cannot be built ({type(exc).__name__}: {exc}); "
                        f"expected {_EXPECTED}") from None
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0][:200]
        raise UserError(f"{who}: its weights do not fit its own model ({first}); expected {_EXPECTED}") from None
    model.eval().to(device)
    return model, {"stage": stage, "num_points": checkpoint_num_points(ckpt), "path": str(path)}


def load_estimator(ckpt: str | Path | None, device: str = "cpu", cfg: Any = None) -> Any:
    """An estimator from ``baseline:NAME`` or a checkpoint path.

    Args:
        ckpt: ``baseline:NAME`` (a registered ``estimator``) or the path of a checkpoint.
        device: Device of the model.
        cfg: The composed config: ``cfg.sampling.num_candidates`` / ``.steps`` / ``.keep_ratio`` /
            ``.refine`` set K, H, ρ and the refinement; ``cfg.ranker`` and ``cfg.aggregator`` the ranker and aggregator
            (ground-truth rankers are allowed: this is for ``rfmpose eval``); ``cfg.backend`` and
            ``cfg.precision`` how the networks run (:mod:`rfmpose.inference.backends`).

    Returns:
        An object with ``estimate_samples(batch) -> {"R", "t"[, "size"]}`` and a ``name``: a
        :class:`rfmpose.PoseEstimator` for a checkpoint.

    Raises:
        UserError: No ckpt, unknown baseline, or a missing / unreadable / corrupt / foreign
            checkpoint, naming the path and what was expected.
    """
    if ckpt is None or str(ckpt).strip() == "":
        raise UserError(f"no checkpoint given: set ckpt=PATH to {_EXPECTED}")
    text = str(ckpt)
    k, h, options = sampling_options(cfg)  # a bad setting is an error for baselines too
    if text.startswith(BASELINE_PREFIX):
        return _build_baseline(text[len(BASELINE_PREFIX):].strip())
    from rfmpose.api import PoseEstimator

    seed = int(cfg.get("seed", 0) or 0) if cfg is not None else 0
    return PoseEstimator.from_checkpoint(text, device=device, num_candidates=k, steps=h, seed=seed,
                                         evaluation=True, **options)
