"""Estimators from a checkpoint path or a registered baseline name.

``load_estimator("baseline:centroid")`` builds the registered estimator ``centroid``;
``load_estimator("runs/fm/last.ckpt")`` reads the checkpoint, checks
``checkpoint["rfmpose"]["stage"]`` and loads the Lightning module of that stage
(``fm``: :class:`rfmpose.training.fm.FlowMatchingModule`, ``ppo``:
:class:`rfmpose.training.ppo.PPOModule`), wrapped so that ``estimate(batch)`` uses the
inference settings of ``cfg.sampling``.
"""

from __future__ import annotations

import importlib
import inspect
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from rfmpose.config import fraction_setting, int_setting
from rfmpose.config import to_plain as _plain
from rfmpose.errors import UserError

BASELINE_PREFIX = "baseline:"

#: Stage → (module, class) of the Lightning module that loads it.
STAGES: dict[str, tuple[str, str]] = {
    "fm": ("rfmpose.training.fm", "FlowMatchingModule"),
    "ppo": ("rfmpose.training.ppo", "PPOModule"),
}

_EXPECTED = "a .ckpt file written by `rfmpose fit` (or ckpt=baseline:NAME, e.g. baseline:centroid)"


class ModuleEstimator:
    """A trained Lightning module as an estimator: ``estimate(batch)`` on its device, no grad.

    Args:
        module: A module with ``estimate(batch, num_candidates=, steps=, **options)``.
        num_candidates: K, candidates sampled per object.
        steps: H, integration steps.
        device: Where the batch is moved.
        name: Row label of reports.
        options: Further keyword arguments of ``module.estimate`` (``ranker``, ``aggregator``,
            ``keep_ratio``); only those its signature accepts are passed.
    """

    def __init__(self, module: Any, num_candidates: int, steps: int, device: str = "cpu",
                 name: str = "model", options: Mapping[str, Any] | None = None) -> None:
        self.module = module
        self.num_candidates = int(num_candidates)
        self.steps = int(steps)
        self.device = torch.device(device)
        self.name = name
        try:
            params = inspect.signature(module.estimate).parameters
            accepts_all = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
        except (TypeError, ValueError):
            params, accepts_all = {}, False
        self.options = {k: v for k, v in (options or {}).items()
                        if v is not None and (accepts_all or k in params)}
        # Build the ranker and aggregator now, so a bad setting is a one-line error before any
        # work is done rather than a stack trace in the first batch.
        from rfmpose.inference.rankers import keep_count
        from rfmpose.registry import build

        for kind in ("ranker", "aggregator"):
            spec = self.options.get(kind)
            if isinstance(spec, (str, Mapping)):
                try:
                    self.options[kind] = build(kind, spec)
                except (TypeError, ValueError) as exc:
                    raise UserError(f"{kind}: {exc}") from None
        if "keep_ratio" in self.options:
            try:
                keep_count(self.num_candidates, float(self.options["keep_ratio"]))
            except (TypeError, ValueError) as exc:
                raise UserError(f"sampling.keep_ratio: {exc}") from None

    def estimate(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """Poses of a batch of object samples."""
        moved = {k: v.to(self.device) if isinstance(v, torch.Tensor) else v
                 for k, v in batch.items()}
        with torch.no_grad():
            return self.module.estimate(moved, num_candidates=self.num_candidates,
                                        steps=self.steps, **self.options)

    __call__ = estimate



def _sampling(cfg: Any) -> tuple[int, int, dict[str, Any]]:
    """K, H and the inference options (ranker, aggregator, keep ratio) of a composed config.

    Raises:
        UserError: ``sampling.num_candidates`` or ``sampling.steps`` not an integer >= 1, or
            ``sampling.keep_ratio`` not a fraction in (0, 1].
    """
    sampling = (cfg.get("sampling") if cfg is not None else None) or {}
    options = {
        "keep_ratio": sampling.get("keep_ratio"),
        "ranker": _plain(cfg.get("ranker")) if cfg is not None else None,
        "aggregator": _plain(cfg.get("aggregator")) if cfg is not None else None,
    }
    k = int_setting("sampling.num_candidates", sampling.get("num_candidates", 50))
    h = int_setting("sampling.steps", sampling.get("steps", 20))
    if options["keep_ratio"] is not None:
        options["keep_ratio"] = fraction_setting("sampling.keep_ratio", options["keep_ratio"])
    return k, h, options


def _build_baseline(name: str) -> Any:
    from rfmpose import registry

    try:
        est = registry.build("estimator", name)
    except registry.RegistryError as exc:
        raise UserError(f"ckpt={BASELINE_PREFIX}{name}: {exc}") from None
    if not getattr(est, "name", None):
        est.name = f"baseline: {name}"
    return est


def read_checkpoint(path: Path) -> tuple[dict[str, Any], bool]:
    """The checkpoint dict and whether ``weights_only`` loading sufficed.

    ``weights_only=True`` is tried first; a checkpoint holding other Python objects (Lightning
    hyper-parameters, OmegaConf configs) is read again without it, since the user named it.

    Raises:
        UserError: Missing, not a file, unreadable, corrupt, or not an rfmpose checkpoint.
    """
    if not path.exists():
        raise UserError(f"checkpoint {path} does not exist; expected {_EXPECTED}")
    if not path.is_file():
        raise UserError(f"checkpoint {path} is not a file; expected {_EXPECTED}")
    weights_only = True
    try:
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as exc:
            if "weights only" not in str(exc).lower() and "weights_only" not in str(exc):
                raise
            weights_only = False
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except PermissionError:
        raise UserError(f"checkpoint {path} is not readable (permission denied)") from None
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(
            f"checkpoint {path} cannot be read ({type(exc).__name__}: {reason[:200]}); "
            f"expected {_EXPECTED}"
        ) from None
    if not isinstance(ckpt, Mapping) or not isinstance(ckpt.get("rfmpose"), Mapping):
        raise UserError(
            f"checkpoint {path} is not an rfmpose checkpoint (no 'rfmpose' entry with the "
            f"stage); expected {_EXPECTED}"
        )
    return dict(ckpt), weights_only


def load_estimator(ckpt: str | Path | None, device: str = "cpu", cfg: Any = None) -> Any:
    """An estimator from ``baseline:NAME`` or a checkpoint path.

    Args:
        ckpt: ``baseline:NAME`` (a registered ``estimator``) or the path of a checkpoint.
        device: Device of the model.
        cfg: The composed config: ``cfg.sampling.num_candidates`` / ``.steps`` / ``.keep_ratio``
            set K, H and ρ; ``cfg.ranker`` and ``cfg.aggregator`` the ranker and aggregator
            (passed when the module's ``estimate`` takes them).

    Returns:
        An object with ``estimate(batch) -> {"R", "t"[, "size"]}`` and a ``name``.

    Raises:
        UserError: No ckpt, unknown baseline, or a missing / unreadable / corrupt / foreign
            checkpoint, naming the path and what was expected.
    """
    if ckpt is None or str(ckpt).strip() == "":
        raise UserError(f"no checkpoint given: set ckpt=PATH to {_EXPECTED}")
    text = str(ckpt)
    k, h, options = _sampling(cfg)  # a bad setting is an error for baselines too
    if text.startswith(BASELINE_PREFIX):
        return _build_baseline(text[len(BASELINE_PREFIX):].strip())
    path = Path(text).expanduser()
    meta, weights_only = read_checkpoint(path)
    stage = meta["rfmpose"].get("stage")
    if stage not in STAGES:
        raise UserError(
            f"checkpoint {path} has unknown stage {stage!r}; expected one of "
            f"{', '.join(STAGES)}"
        )
    module_name, class_name = STAGES[stage]
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise UserError(
            f"checkpoint {path} is a stage-{stage} checkpoint but {module_name}.{class_name} "
            f"is not available in this install ({exc})"
        ) from None
    kwargs: dict[str, Any] = {"map_location": device}
    try:
        if "weights_only" in inspect.signature(cls.load_from_checkpoint).parameters:
            kwargs["weights_only"] = weights_only
    except (TypeError, ValueError):
        pass
    try:
        module = cls.load_from_checkpoint(str(path), **kwargs)
    except UserError:
        raise
    except (KeyError, RuntimeError, TypeError) as exc:
        raise UserError(
            f"checkpoint {path} does not fit {class_name} ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0][:200] if str(exc) else ''}); expected {_EXPECTED}"
        ) from None
    if hasattr(module, "eval"):
        module.eval()
    if hasattr(module, "to"):
        module = module.to(device)
    return ModuleEstimator(module, k, h, device=device, name=f"{stage}: {path.stem}",
                           options=options)
