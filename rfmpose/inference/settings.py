"""Inference settings: every choice of how a trained model turns clouds into poses, in one object.

:class:`InferenceSettings` is the one place where K, H, ρ and the other inference defaults live.
It goes as one object from :class:`rfmpose.PoseEstimator` through
:meth:`PoseModel.estimate <rfmpose.models.pose_model.PoseModel.estimate>` to the ranker;
validation during training, tracking and ``rfmpose export`` hold one too.

How the values combine (the one rule): a setting is its default here unless the user sets it
(``PoseEstimator.from_checkpoint(settings=...)`` in Python; ``sampling.*``, ``ranker=``,
``aggregator=``, ``cloud_filter=``, ``backend=``, ``precision=`` on the command line, read by
:func:`from_config`). A checkpoint contributes its model and its point count
(``num_points: None``), and its cloud filter only where ``cloud_filter`` is None: nothing else
it stored from training changes how it is run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

from rfmpose.config import fraction_setting, int_setting
from rfmpose.config import to_plain
from rfmpose.errors import UserError
from rfmpose.inference.refinement import Refinement

@dataclass(frozen=True)
class InferenceSettings:
    """How a model estimates poses (config: the ``sampling`` section and the top-level groups).

    Attributes:
        num_candidates: K, pose candidates drawn per object.
        steps: H, integration steps of the flow from the prior to a pose.
        keep_ratio: ρ, the fraction of candidates the ranker keeps (the paper: 0.6; here 0.3,
            docs/changelog.md v5).
        ranker: Ranker spec (a name, a mapping with ``name``, or an instance): ``auto`` ranks by
            the best score the model has (its scorer, else its critic, else its box fit).
        aggregator: Aggregator spec: ``mode``, the mean of the densest mode of the kept.
        cloud_filter: Cloud filter spec run on the points first (``trim``: drop far points;
            ``none``); None: the filter the model was trained with.
        refine: Refinement passes after the first estimate (a
            :class:`~rfmpose.inference.refinement.Refinement`, a mapping of its fields, an int of
            passes, or None: off).
        backend: How the networks run: ``fused`` (the reference's poses, faster), ``torch``
            (the reference), ``compiled`` or ``onnx`` (docs/deployment.md).
        precision: ``fp32``, or ``bf16`` / ``fp16`` networks (torch backends, for GPUs).
        num_points: Points each cloud is resampled to (None: the checkpoint's, else 512).
        max_batch: Objects per forward pass of a Python batch (larger inputs are split).
    """

    num_candidates: int = 50
    steps: int = 20
    keep_ratio: float = 0.3
    ranker: Any = "auto"
    aggregator: Any = "mode"
    cloud_filter: Any = "trim"
    refine: Any = field(default_factory=Refinement)
    backend: str = "fused"
    precision: str = "fp32"
    num_points: Optional[int] = None
    max_batch: int = 64

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: normalise once, here
        set_(self, "num_candidates", int_setting("num_candidates", self.num_candidates))
        set_(self, "steps", int_setting("steps", self.steps))
        set_(self, "keep_ratio", fraction_setting("keep_ratio", self.keep_ratio))
        set_(self, "max_batch", int_setting("max_batch", self.max_batch))
        if self.num_points is not None:
            set_(self, "num_points", int_setting("num_points", self.num_points))
        set_(self, "refine", Refinement.of(to_plain(self.refine)))
        # backend and precision are checked where the networks are built (rfmpose.inference.backends)
        for name in ("ranker", "aggregator", "cloud_filter", "backend", "precision"):
            set_(self, name, to_plain(getattr(self, name)))

    def replace(self, **changes: Any) -> "InferenceSettings":
        """A copy with ``changes`` (checked as the constructor checks)."""
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """Plain data (configs, checkpoints, export folders): specs as they are, ``refine`` as a mapping."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {**out, "refine": self.refine.as_dict()}

    @classmethod
    def of(cls, value: Any) -> "InferenceSettings":
        """Settings from an instance, None (the defaults) or a mapping of fields (the rest default).

        Raises:
            UserError: An unknown field (named) or an invalid value.
        """
        if isinstance(value, cls):
            return value
        plain = dict(to_plain(value or {}))
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(plain) - set(names))
        if unknown:
            raise UserError(f"unknown inference setting {unknown[0]!r}; expected one of {', '.join(names)}")
        return cls(**plain)


#: The settings that live in the config's ``sampling`` section (the others are groups or
#: top-level keys of their own).
SAMPLING_FIELDS = ("num_candidates", "steps", "keep_ratio", "refine")


def _sampling_schema() -> type:
    """The structured schema of the ``sampling`` section, made from :class:`InferenceSettings`'s
    own fields (so that their defaults exist once). It fixes the keys (a mistyped one is refused);
    the values are typed ``Any`` so that :func:`from_config` checks them with messages that say
    what was expected."""
    defaults = InferenceSettings()
    fields = [(name, Any, field(default=getattr(defaults, name))) for name in SAMPLING_FIELDS if name != "refine"]
    refine = dataclasses.make_dataclass("RefineSchema", [(f.name, Any, field(default=f.default))
                                                         for f in dataclasses.fields(Refinement)])
    fields.append(("refine", Optional[refine], field(default_factory=refine)))
    return dataclasses.make_dataclass("SamplingSchema", fields)


#: The schema of ``sampling`` (registered with the training schemas,
#: :func:`rfmpose.training.settings.register_configs`).
SamplingSchema = _sampling_schema()


def from_config(cfg: Any, **changes: Any) -> InferenceSettings:
    """The inference settings of a composed config: ``sampling`` (K, H, ρ, ``refine``; null
    refine: off), the ``ranker``, ``aggregator`` and ``cloud_filter`` groups, ``backend`` and
    ``precision``; ``changes`` override them (e.g. the validation ranker of a recipe). A key the
    config lacks keeps its default.

    Raises:
        UserError: A bad value, naming its config key.
    """
    values: dict[str, Any] = {}
    sampling = (cfg.get("sampling") if cfg is not None else None) or {}
    for name in SAMPLING_FIELDS:
        if name in sampling:
            values[name] = to_plain(sampling[name])
    for name in ("ranker", "aggregator", "cloud_filter", "backend", "precision"):
        if cfg is not None and cfg.get(name) is not None:
            values[name] = to_plain(cfg.get(name))
    values.update(changes)
    try:
        return InferenceSettings(**values)
    except UserError as exc:
        text = str(exc)
        for name in SAMPLING_FIELDS:  # name the config key
            if text.startswith(f"{name}="):
                raise UserError(f"sampling.{text}") from None
        raise
