"""Checkpoints of older rfmpose versions, read as today's: the one place that knows old layouts.

Checkpoints written before the model/recipe split have no ``model`` spec in
``checkpoint["rfmpose"]``: :func:`model_spec` rebuilds it from their flat hyper-parameters and
:func:`inference_state` / :func:`upgrade_ppo_state` rename their stage-2 weights. Tests read
hand-built files of each old layout (``tests/metrics/test_loading.py``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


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
