"""The typed settings of the two training recipes: the one place where their defaults live.

Each dataclass is three things at once:

* the schema of a config section (registered with Hydra's ConfigStore by :func:`register_configs`,
  so ``rfmpose fit stage=ppo ppo.sigma=0.3`` is type-checked and a mistyped key is refused);
* the validated settings a LightningModule is built from (``__post_init__`` checks ranges and
  choices and raises ``ValueError`` naming the setting);
* the hyper-parameters a checkpoint stores (``dataclasses.asdict``).

The YAML files of ``configs/stage/`` set only what a stage changes from these defaults. Defaults
marked "ours" are choices where the paper is silent (docs/training.md lists them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, TypeVar

from rfmpose.inference.settings import SamplingSchema

T = TypeVar("T")


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}, got {value!r}")


def _at_least(name: str, value: Any, minimum: float) -> None:
    if not value >= minimum:
        raise ValueError(f"{name} must be >= {minimum:g}, got {value}")


@dataclass
class LossSettings:
    """Stage-1 loss (config section ``loss``).

    Attributes:
        repeats: (t, x0) draws per encoded object and step (GenPose's repeat_num).
        time_sampling: ``uniform`` or ``logit_normal`` training times.
        logit_normal_mean: Mean of the logit-normal time distribution.
        logit_normal_std: Standard deviation of the logit-normal time distribution.
        size_weight: Weight of the size head's loss next to the CFM loss.
    """

    repeats: int = 20
    time_sampling: str = "uniform"
    logit_normal_mean: float = 0.0
    logit_normal_std: float = 1.0
    size_weight: float = 1.0

    def __post_init__(self) -> None:
        _at_least("loss.repeats", self.repeats, 1)
        _choice("loss.time_sampling", self.time_sampling, ("uniform", "logit_normal"))


@dataclass
class OptimSettings:
    """Stage-1 optimisation (config section ``optim``).

    Attributes:
        optimizer: ``adam`` or ``adamw``.
        lr: Peak learning rate.
        weight_decay: Weight decay.
        betas: Adam betas.
        warmup_steps: Linear warm-up steps.
        schedule: ``exponential``, ``cosine`` or ``constant`` after the warm-up.
        decay_rate: Exponential decay factor per ``decay_steps``.
        decay_steps: Steps per ``decay_rate`` factor.
        min_lr_ratio: Floor of the learning-rate multiplier (and end point of the cosine).
        total_steps: Steps of the cosine schedule (None: the trainer's estimate).
        clip_grad_norm: Gradient-norm clip inside the module (None or 0: off).
        ema_decay: Decay of the moving average of the weights that inference uses (0: off).
        ema_warmup: Use ``min(ema_decay, (1 + n)/(10 + n))`` at update n.
    """

    optimizer: str = "adam"
    lr: float = 1e-3
    weight_decay: float = 0.0
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    warmup_steps: int = 100
    schedule: str = "exponential"
    decay_rate: float = 0.5
    decay_steps: int = 10000
    min_lr_ratio: float = 0.01
    total_steps: Optional[int] = None
    clip_grad_norm: Optional[float] = 1.0
    ema_decay: float = 0.999
    ema_warmup: bool = True

    def __post_init__(self) -> None:
        _choice("optim.optimizer", self.optimizer, ("adam", "adamw"))
        _choice("optim.schedule", self.schedule, ("constant", "exponential", "cosine"))
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"optim.ema_decay must be in [0, 1), got {self.ema_decay}")


@dataclass
class PPOSettings:
    """Stage-2 settings (config section ``ppo``); "paper" marks the values the paper states.

    Attributes:
        sigma: Standard deviation σ of the Gaussian actions (paper: 0.2).
        sigma_start: σ of the actions at flow time 0, falling linearly to ``sigma`` at time 1
            (None: ``sigma`` at every step). One action of σ = 0.2 moves a final pose by about
            0.2°, so exploration never reaches another basin; a σ of 10 early moves it by about
            10° while the late, precise steps keep a small σ (ours).
        rollout_steps: Integration steps H of the rollouts (paper: the inference H; None: the
            validation settings' H, ``sampling.steps``).
        exploration: Registered exploration strategy (kind ``exploration``): ``one_step``
            (default: noise at one step of each trajectory, group baseline) or ``every_step``
            (the paper's: every action drawn, GAE advantages).
        rollouts_per_object: Trajectories K' per training object (per group with ``one_step``).
        groups_per_object: ``one_step``: groups (prior draw and noisy step) per object.
        ppo_epochs: Passes of the actor over each rollout's transitions.
        minibatch_size: Transitions per actor step (0: all of an update's).
        clip_range: ε of the clipped surrogate.
        gae_lambda: λ of GAE (γ = 1, paper).
        target_kl: Stop an update's actor epochs once the approximate KL exceeds this (0: never).
        value_target: ``return`` (``Â + V_old``) or ``advantage`` (the paper's equation).
        actor_optimizer: ``sgd`` (plain gradient steps) or ``adam``.
        actor_lr: Learning rate of the policy.
        actor_clip_grad_norm: Gradient-norm clip of the actor.
        train_encoder: Also fine-tune the point encoder (the size head then reads a frozen copy).
        critic_points: Cloud points the critic reads in each state's frame (0: the paper's
            critic, which sees only the global feature).
        critic_hidden_dim: Width of the critic.
        critic_lr: Learning rate of the critic (Adam).
        critic_epochs: Passes of the critic over each update's states.
        critic_minibatch_size: States per critic step (0: all).
        critic_clip_grad_norm: Gradient-norm clip of the critic.
        critic_warmup_updates: ``every_step``: updates in which only the critic learns.
        tau_rot_deg: τ_R of the rotation reward (degrees).
        tau_trans_cm: τ_T of the translation reward (cm).
        reward_bonus: b, the bonus inside the threshold (paper: 1).
        max_ratio: Stop with an error if a ratio leaves ``[1/max_ratio, max_ratio]``.
    """

    sigma: float = 0.2
    sigma_start: Optional[float] = None
    rollout_steps: Optional[int] = None
    exploration: str = "one_step"
    rollouts_per_object: int = 8
    groups_per_object: int = 4
    ppo_epochs: int = 1
    minibatch_size: int = 0
    clip_range: float = 0.1
    gae_lambda: float = 0.95
    target_kl: float = 0.02
    value_target: str = "return"
    actor_optimizer: str = "sgd"
    actor_lr: float = 0.07
    actor_clip_grad_norm: float = 0.35
    train_encoder: bool = False
    critic_points: int = 64
    critic_hidden_dim: int = 256
    critic_lr: float = 1e-3
    critic_epochs: int = 8
    critic_minibatch_size: int = 1024
    critic_clip_grad_norm: float = 1.0
    critic_warmup_updates: int = 10
    tau_rot_deg: float = 5.0
    tau_trans_cm: float = 2.0
    reward_bonus: float = 1.0
    max_ratio: float = 100.0

    def __post_init__(self) -> None:
        if not self.sigma > 0:
            raise ValueError(f"ppo.sigma must be > 0, got {self.sigma}")
        if self.sigma_start is not None and not self.sigma_start > 0:
            raise ValueError(f"ppo.sigma_start must be > 0 or null, got {self.sigma_start}")
        _choice("ppo.value_target", self.value_target, ("return", "advantage"))
        _choice("ppo.actor_optimizer", self.actor_optimizer, ("adam", "sgd"))
        if self.rollout_steps is not None:
            _at_least("ppo.rollout_steps", self.rollout_steps, 1)
        for name in ("rollouts_per_object", "groups_per_object", "ppo_epochs", "critic_epochs"):
            _at_least(f"ppo.{name}", getattr(self, name), 1)
        for name in ("minibatch_size", "critic_points", "critic_minibatch_size", "critic_warmup_updates", "target_kl"):
            _at_least(f"ppo.{name}", getattr(self, name), 0)


@dataclass
class ScorerSettings:
    """``stage=scorer`` settings (config section ``scorer``; all ours, not in the paper).

    Attributes:
        network: The scorer's spec (registry kind ``scorer``): name and keyword arguments.
        train_candidates: Candidates the frozen flow draws per training object.
        steps: Integration steps H of those candidates (None: the inference H, ``sampling.steps``).
        lr: Peak learning rate (AdamW).
        weight_decay: Weight decay.
        warmup_steps: Linear warm-up steps, then a cosine decay to 0 at the last step.
        tau_rot_deg: τ of the rotation target ``softmax(−error / τ)`` (degrees).
        tau_trans_cm: τ of the translation target (cm).
        fit_refinement: Also fit the scorer to the candidates of the refinement passes
            (``sampling.refine``): each step, the first pass's estimate (ranked by the scorer
            being fitted, without gradients) starts the warm-started pass that inference runs,
            and its candidates add their own listwise loss.
    """

    network: Dict[str, Any] = field(default_factory=lambda: {"name": "frame_pointnet"})
    train_candidates: int = 16
    steps: Optional[int] = None
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 60
    tau_rot_deg: float = 5.0
    tau_trans_cm: float = 1.0
    fit_refinement: bool = True

    def __post_init__(self) -> None:
        _at_least("scorer.train_candidates", self.train_candidates, 2)
        if self.steps is not None:
            _at_least("scorer.steps", self.steps, 1)
        _at_least("scorer.warmup_steps", self.warmup_steps, 0)
        for name in ("lr", "tau_rot_deg", "tau_trans_cm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"scorer.{name} must be > 0, got {getattr(self, name)}")


def settings(cls: type[T], values: Any, section: str) -> T:
    """``cls`` from a mapping (a config section, saved hyper-parameters) or an instance.

    Raises:
        ValueError: An unknown key (named with its section) or an invalid value.
    """
    if isinstance(values, cls):
        return values
    from rfmpose.config import to_plain

    plain = dict(to_plain(values or {}))
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(plain) - names)
    if unknown:
        raise ValueError(f"unknown setting {section}.{unknown[0]}; known: {', '.join(sorted(names))}")
    return cls(**plain)


def as_dict(value: Any) -> dict[str, Any]:
    """Plain-dict form of a settings dataclass (what checkpoints store)."""
    return dataclasses.asdict(value) if dataclasses.is_dataclass(value) else dict(value)


#: Config sections whose schema is a settings class.
SCHEMAS: Mapping[str, type] = {"loss": LossSettings, "optim": OptimSettings, "ppo": PPOSettings,
                               "scorer": ScorerSettings, "sampling": SamplingSchema}


def register_configs() -> None:
    """Register the schemas with Hydra's ConfigStore as ``rfmpose_settings/<section>``.

    The stage configs put them in place with ``- /rfmpose_settings/ppo@ppo`` in their
    defaults list, so their YAML holds only what differs from the dataclass defaults.
    """
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for section, schema in SCHEMAS.items():
        store.store(group="rfmpose_settings", name=section, node=schema)
