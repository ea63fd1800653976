"""Stage 1: conditional flow matching over pose vectors (``rfmpose fit stage=fm``).

:class:`FlowMatchingModule` takes plain component specs (``{"name": "pointnet2", ...}``) and
builds its encoder, pose parameterisation, integrator, ranker and aggregator through the
registry, so ``save_hyperparameters`` stores stable names and
``FlowMatchingModule.load_from_checkpoint(path)`` needs no Hydra.

Training (method.md, Stage 1): straight paths ``x_t = (1 − t) x0 + t x1`` from
``x0 ~ N(0, I)`` to the data pose ``x1``, target velocity ``u = x1 − x0``, loss
``E‖Γθ(x_t, t | O) − u‖²``. Each object is encoded once and gets ``repeats`` (t, x0) draws;
the feature part of the first head layer is computed once per object too.

Validation samples ``val_num_candidates`` candidates per object with the EMA weights,
averages them with ``val_aggregator`` (chordal mean by default) and logs the NOCS accuracies
``val/5deg2cm``, ``val/5deg5cm``, ``val/10deg2cm``, ``val/10deg5cm`` (category-averaged, as
:class:`rfmpose.metrics.pose_accuracy.PoseAccuracy` computes them) and the mean errors.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn

import rfmpose
from rfmpose.config import to_plain as _plain
from rfmpose.errors import UserError
from rfmpose.inference.pipeline import rank_and_aggregate
from rfmpose.models import encoders as _encoders  # noqa: F401  (registers the encoders)
from rfmpose.models.velocity import VelocityNet
from rfmpose.registry import build

Spec = str | Mapping[str, Any]

_TIME_SAMPLINGS = ("uniform", "logit_normal")
_SCHEDULES = ("constant", "exponential", "cosine")
_OPTIMIZERS = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW}


def straight_path(x1: Tensor, x0: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Point ``x_t = (1 − t) x0 + t x1`` on the straight path and its velocity ``x1 − x0``.

    Args:
        x1: Data poses ``(B, 1, D)`` or ``(B, R, D)``.
        x0: Prior draws ``(B, R, D)``.
        t: Times ``(B, R)``.
    """
    tt = t[..., None]
    return (1.0 - tt) * x0 + tt * x1, x1 - x0


def cfm_loss(velocity_fn: Callable[[Tensor, Tensor], Tensor], x1: Tensor, x0: Tensor, t: Tensor) -> Tensor:
    """Conditional flow-matching loss ``mean ‖v(x_t, t) − (x1 − x0)‖²`` (sum over dimensions).

    Args:
        velocity_fn: ``(x_t (B, R, D), t (B, R)) -> (B, R, D)``.
        x1: Data poses ``(B, D)``.
        x0: Prior draws ``(B, R, D)``.
        t: Times ``(B, R)``.
    """
    xt, target = straight_path(x1[:, None, :], x0, t)
    return (velocity_fn(xt, t) - target).square().sum(-1).mean()


@torch.no_grad()
def ema_step(average: nn.Module, current: nn.Module, decay: float) -> None:
    """Move ``average``'s floating-point parameters and buffers ``1 − decay`` of the way to ``current``'s."""
    ema = list(average.parameters()) + list(average.buffers())
    cur = list(current.parameters()) + list(current.buffers())
    floats = [(e, c) for e, c in zip(ema, cur) if e.is_floating_point()]
    if floats:
        torch._foreach_lerp_([e for e, _ in floats], [c.detach() for _, c in floats], 1.0 - decay)


def sample_times(shape: tuple[int, ...], method: str = "uniform", mean: float = 0.0, std: float = 1.0,
                 device: Any = None, generator: torch.Generator | None = None) -> Tensor:
    """Training times in (0, 1): ``uniform`` or ``logit_normal`` (sigmoid of N(mean, std²))."""
    if method == "uniform":
        return torch.rand(shape, device=device, generator=generator)
    if method == "logit_normal":
        return torch.sigmoid(mean + std * torch.randn(shape, device=device, generator=generator))
    raise ValueError(f"unknown time_sampling {method!r}; expected one of {_TIME_SAMPLINGS}")


def lr_factor(step: int, warmup_steps: int = 0, schedule: str = "exponential",
              decay_rate: float = 0.5, decay_steps: int = 10000, min_lr_ratio: float = 0.0,
              total_steps: int | None = None) -> float:
    """Learning-rate multiplier at optimiser step ``step``: linear warm-up from 1/warmup to 1,
    then ``exponential`` (``decay_rate ** (s / decay_steps)``), ``cosine`` (to ``min_lr_ratio``
    at ``total_steps``) or ``constant``; never below ``min_lr_ratio``."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    s = step - max(warmup_steps, 0)
    if schedule == "constant":
        return 1.0
    if schedule == "exponential":
        return max(min_lr_ratio, decay_rate ** (s / max(decay_steps, 1)))
    if schedule == "cosine":
        span = max((total_steps or 1) - max(warmup_steps, 0), 1)
        progress = min(1.0, s / span)
        return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
    raise ValueError(f"unknown lr schedule {schedule!r}; expected one of {_SCHEDULES}")



class FlowMatchingModule(L.LightningModule):
    """Flow-matching pretraining of Γθ and sampling of pose candidates.

    Args:
        encoder: Encoder spec (registry kind ``encoder``).
        pose: Pose parameterisation spec (kind ``pose``).
        velocity: Keyword arguments of :class:`rfmpose.models.velocity.VelocityNet` (sizes are
            taken from the encoder and the pose parameterisation).
        integrator: Integrator spec used for validation and :meth:`estimate`.
        aggregator: Default aggregator of :meth:`estimate` (kind ``aggregator``).
        ranker: Default ranker of :meth:`estimate` (kind ``ranker``; no critic in this stage).
        val_aggregator: Aggregator of validation (``mean``: chordal mean).
        repeats: (t, x0) draws per encoded object and step (R).
        time_sampling: ``uniform`` or ``logit_normal``.
        logit_normal_mean: Mean of the logit-normal time distribution.
        logit_normal_std: Standard deviation of the logit-normal time distribution.
        optimizer: ``adam`` or ``adamw``.
        lr: Peak learning rate.
        weight_decay: Weight decay.
        betas: Adam betas.
        warmup_steps: Linear warm-up steps.
        schedule: ``exponential``, ``cosine`` or ``constant`` after the warm-up.
        decay_rate: Exponential decay factor per ``decay_steps``.
        decay_steps: Steps per ``decay_rate`` factor.
        min_lr_ratio: Floor of the multiplier (and end point of the cosine).
        total_steps: Steps of the cosine schedule (None: the trainer's estimate).
        clip_grad_norm: Gradient-norm clip inside the module (None or 0: off; a trainer-level
            ``gradient_clip_val`` takes precedence).
        ema_decay: Decay of the exponential moving average of the weights (0: off).
        ema_warmup: Use ``min(ema_decay, (1 + n)/(10 + n))`` at update n, so short runs
            are not dominated by the initial weights.
        val_num_candidates: K of validation.
        val_steps: H of validation.
        keep_ratio: Default ρ of :meth:`estimate`.
        num_points: Points per cloud of the training data (the Python API resamples to it).
        size_head: Size-head spec (kind ``size_head``) trained jointly on the label's metric box
            size, or None for none (checkpoints from before size heads load as None).
        size_weight: Weight of the size head's loss next to the CFM loss.
    """

    def __init__(
        self,
        encoder: Spec = "pointnet",
        pose: Spec = "rot6d",
        velocity: Mapping[str, Any] | None = None,
        integrator: Spec = "euler",
        aggregator: Spec = "markley",
        ranker: Spec = "none",
        val_aggregator: Spec = "mean",
        repeats: int = 20,
        time_sampling: str = "uniform",
        logit_normal_mean: float = 0.0,
        logit_normal_std: float = 1.0,
        optimizer: str = "adam",
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        betas: tuple[float, float] | list[float] = (0.9, 0.999),
        warmup_steps: int = 100,
        schedule: str = "exponential",
        decay_rate: float = 0.5,
        decay_steps: int = 10000,
        min_lr_ratio: float = 0.0,
        total_steps: int | None = None,
        clip_grad_norm: float | None = 1.0,
        ema_decay: float = 0.999,
        ema_warmup: bool = True,
        val_num_candidates: int = 50,
        val_steps: int = 20,
        keep_ratio: float = 0.6,
        num_points: int | None = None,
        size_head: Spec | None = None,
        size_weight: float = 1.0,
    ) -> None:
        super().__init__()
        # Everything stored is plain Python, so checkpoints also load with weights_only=True.
        self.save_hyperparameters({k: _plain(v) for k, v in dict(
            encoder=encoder, pose=pose, velocity=velocity, integrator=integrator,
            aggregator=aggregator, ranker=ranker, val_aggregator=val_aggregator, repeats=repeats,
            time_sampling=time_sampling, logit_normal_mean=logit_normal_mean,
            logit_normal_std=logit_normal_std, optimizer=optimizer, lr=lr,
            weight_decay=weight_decay, betas=betas, warmup_steps=warmup_steps, schedule=schedule,
            decay_rate=decay_rate, decay_steps=decay_steps, min_lr_ratio=min_lr_ratio,
            total_steps=total_steps, clip_grad_norm=clip_grad_norm, ema_decay=ema_decay,
            ema_warmup=ema_warmup, val_num_candidates=val_num_candidates, val_steps=val_steps,
            keep_ratio=keep_ratio, num_points=num_points, size_head=size_head,
            size_weight=size_weight).items()})
        if time_sampling not in _TIME_SAMPLINGS:
            raise ValueError(f"unknown time_sampling {time_sampling!r}; expected one of {_TIME_SAMPLINGS}")
        if schedule not in _SCHEDULES:
            raise ValueError(f"unknown lr schedule {schedule!r}; expected one of {_SCHEDULES}")
        if optimizer not in _OPTIMIZERS:
            raise ValueError(f"unknown optimizer {optimizer!r}; expected one of {sorted(_OPTIMIZERS)}")
        if repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {repeats}")
        if not 0.0 <= ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {ema_decay}")

        self.pose = build("pose", self.hparams.pose)
        enc = build("encoder", self.hparams.encoder)
        vel_kwargs = dict(self.hparams.velocity or {})
        vel = VelocityNet(feature_dim=enc.feature_dim, pose_dim=self.pose.dim,
                          rot_dim=self.pose.rot_dim, **vel_kwargs)
        nets = {"encoder": enc, "velocity": vel}
        if size_head is not None:
            nets["size"] = build("size_head", self.hparams.size_head, feature_dim=enc.feature_dim)
        self.net = nn.ModuleDict(nets)
        self.ema_net = copy.deepcopy(self.net).requires_grad_(False)
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))
        self.integrator = build("integrator", self.hparams.integrator)
        self.aggregator = build("aggregator", self.hparams.aggregator)
        self.ranker = build("ranker", self.hparams.ranker)
        if getattr(self.ranker, "needs_ground_truth", False):
            raise ValueError(
                f"ranker {self.hparams.ranker!r} reads ground truth: it is for `rfmpose eval` "
                "ablations only, not for training, validation or prediction"
            )
        self.val_aggregator = build("aggregator", self.hparams.val_aggregator)

        from rfmpose.metrics.pose_accuracy import PoseAccuracy

        self.val_accuracy = PoseAccuracy()

    # -- construction from a composed config --------------------------------------------------
    @classmethod
    def from_config(cls, cfg: Any) -> "FlowMatchingModule":
        """The module of a composed rfmpose config (``encoder``, ``pose``, ``integrator``,
        ``aggregator``, ``ranker`` groups; ``model`` (velocity net, size head), ``loss``,
        ``optim``, ``val`` sections of
        ``stage=fm``; ``sampling`` for validation's K and H and the keep ratio)."""
        c = _plain(cfg)
        model = c.get("model") or {}
        val = c.get("val") or {}
        sampling = c.get("sampling") or {}
        kwargs: dict[str, Any] = dict(
            encoder=c["encoder"], pose=c["pose"], velocity=model.get("velocity"),
            integrator=c.get("integrator", "euler"), aggregator=c.get("aggregator", "markley"),
            ranker=c.get("ranker", "none"),
            val_num_candidates=sampling.get("num_candidates", 50),
            val_steps=sampling.get("steps", 20), keep_ratio=sampling.get("keep_ratio", 0.6),
            num_points=(c.get("data") or {}).get("num_points"),
            size_head=model.get("size_head"),
        )
        if "aggregator" in val:
            kwargs["val_aggregator"] = val["aggregator"]
        for section in ("loss", "optim"):
            for key, value in (c.get(section) or {}).items():
                if key in kwargs:
                    raise UserError(f"config key {section}.{key} clashes with another setting")
                kwargs[key] = value
        try:
            return cls(**kwargs)
        except TypeError as exc:
            raise UserError(f"stage=fm settings: {exc}") from None

    # -- networks -----------------------------------------------------------------------------
    def _nets(self, use_ema: bool) -> nn.ModuleDict:
        return self.ema_net if use_ema and self.hparams.ema_decay > 0 else self.net

    @property
    def has_size_head(self) -> bool:
        """Whether this model predicts object sizes."""
        return "size" in self.net

    def condition(self, points: Tensor, use_ema: bool = True, return_feature: bool = False):
        """Per-object conditioning: ``(cond (B, ·), centroid (B, 3))`` of clouds ``(B, N, 3)``.

        ``cond`` goes to :meth:`velocity`; it holds the encoder feature's contribution to
        the first head layer, computed once per object. With ``return_feature`` the encoder
        feature ``(B, F)`` comes third.
        """
        nets = self._nets(use_ema)
        feature = nets["encoder"](points)
        out = (nets["velocity"].condition(feature), points.mean(1))
        return (*out, feature) if return_feature else out

    def predict_size(self, feature: Tensor, use_ema: bool = True) -> Tensor | None:
        """Metric box sizes ``(B, 3)`` from encoder features, or None without a size head."""
        if not self.has_size_head:
            return None
        return self._nets(use_ema)["size"](feature)

    def velocity(self, x: Tensor, t: Tensor | float, cond: Tensor, use_ema: bool = True) -> Tensor:
        """Γθ at candidates ``x (B, K, D)`` and times ``t`` for the objects of ``cond``."""
        return self._nets(use_ema)["velocity"].velocity(x, t, cond)

    def encode_pose(self, rotation: Tensor, translation: Tensor, points: Tensor) -> Tensor:
        """Pose vectors ``(B, [K,] D)`` of poses relative to the clouds' centroids."""
        centroid = points.mean(1)
        if rotation.dim() == 4:
            centroid = centroid[:, None]
        return self.pose.encode(rotation, translation, centroid)

    # -- training -----------------------------------------------------------------------------
    def losses(self, batch: Mapping[str, Any], use_ema: bool = False) -> dict[str, Tensor]:
        """``{"cfm": ..., ["size": ...,] "total": cfm + size_weight · size}`` of a batch, with
        ``repeats`` (t, x0) draws per object for the CFM loss."""
        points = batch["points"]
        x1 = self.encode_pose(batch["R"], batch["t"], points)
        cond, _, feature = self.condition(points, use_ema=use_ema, return_feature=True)
        b, r, d = x1.shape[0], int(self.hparams.repeats), x1.shape[-1]
        t = sample_times((b, r), self.hparams.time_sampling, self.hparams.logit_normal_mean,
                         self.hparams.logit_normal_std, device=x1.device)
        x0 = torch.randn(b, r, d, device=x1.device, dtype=x1.dtype)
        out = {"cfm": cfm_loss(lambda x, tt: self.velocity(x, tt, cond, use_ema=use_ema), x1, x0, t)}
        out["total"] = out["cfm"]
        if self.has_size_head:
            out["size"] = self._nets(use_ema)["size"].loss(feature, batch["size"])
            out["total"] = out["cfm"] + float(self.hparams.size_weight) * out["size"]
        return out

    def loss(self, batch: Mapping[str, Any], use_ema: bool = False) -> Tensor:
        """Training loss of a batch: CFM (+ weighted size loss with a size head)."""
        return self.losses(batch, use_ema)["total"]

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor:
        """One CFM step (and size-head step)."""
        losses = self.losses(batch)
        b = batch["points"].shape[0]
        self.log("train/loss", losses["total"], prog_bar=True, batch_size=b)
        if "size" in losses:
            self.log("train/cfm_loss", losses["cfm"], batch_size=b)
            self.log("train/size_loss", losses["size"], batch_size=b)
        return losses["total"]

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None):
        """Clip by norm at ``clip_grad_norm`` unless the trainer sets its own clipping."""
        if gradient_clip_val is not None:
            super().configure_gradient_clipping(optimizer, gradient_clip_val, gradient_clip_algorithm)
        elif self.hparams.clip_grad_norm:
            self.clip_gradients(optimizer, gradient_clip_val=float(self.hparams.clip_grad_norm),
                                gradient_clip_algorithm="norm")

    def on_before_optimizer_step(self, optimizer) -> None:
        """Log the gradient norm (before clipping) every ``log_every_n_steps``."""
        if self.trainer is not None and self.global_step % max(self.trainer.log_every_n_steps, 1) == 0:
            grads = [p.grad for p in self.net.parameters() if p.grad is not None]
            if grads:
                norm = torch.linalg.vector_norm(torch.stack([g.norm() for g in grads]))
                self.log("train/grad_norm", norm)

    def optimizer_step(self, *args: Any, **kwargs: Any) -> None:
        """The optimiser step, then the EMA update (here rather than in ``on_train_batch_end``,
        which runs after the callbacks', so a checkpoint saved there has the updated EMA)."""
        super().optimizer_step(*args, **kwargs)
        self.update_ema()

    @torch.no_grad()
    def update_ema(self) -> None:
        """One EMA update of :attr:`ema_net` towards :attr:`net`."""
        decay = float(self.hparams.ema_decay)
        if decay <= 0:
            return
        n = int(self.ema_updates)
        if self.hparams.ema_warmup:
            decay = min(decay, (1.0 + n) / (10.0 + n))
        ema_step(self.ema_net, self.net, decay)
        self.ema_updates += 1

    def configure_optimizers(self):
        """Adam/AdamW with warm-up then exponential or cosine decay, stepped every batch."""
        hp = self.hparams
        opt = _OPTIMIZERS[hp.optimizer](self.net.parameters(), lr=hp.lr, betas=tuple(hp.betas),
                                        weight_decay=hp.weight_decay)
        total = hp.total_steps
        if total is None and hp.schedule == "cosine" and self.trainer is not None:
            total = int(self.trainer.estimated_stepping_batches)
        kw = dict(warmup_steps=hp.warmup_steps, schedule=hp.schedule, decay_rate=hp.decay_rate,
                  decay_steps=hp.decay_steps, min_lr_ratio=hp.min_lr_ratio, total_steps=total)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: lr_factor(step, **kw))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    # -- validation ---------------------------------------------------------------------------
    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        """Sample K candidates with the EMA weights, aggregate, accumulate accuracies."""
        b = batch["points"].shape[0]
        self.log("val/loss", self.loss(batch, use_ema=True), batch_size=b, sync_dist=True)
        out = self.estimate(batch, num_candidates=int(self.hparams.val_num_candidates),
                            steps=int(self.hparams.val_steps), aggregator=self.val_aggregator)
        self.val_accuracy.update(out, batch)
        self._log_size_error(out, batch)

    def _log_size_error(self, out: Mapping[str, Tensor], batch: Mapping[str, Any]) -> None:
        if "size" in out and batch.get("size") is not None:
            from rfmpose.metrics.errors import relative_size_error

            # over instances (rfmpose eval also reports the per-category average)
            rel = relative_size_error(out["size"], batch["size"]).mean()
            self.log("val/size_rel_err", rel, batch_size=batch["points"].shape[0], sync_dist=True)

    def on_validation_epoch_end(self) -> None:
        """Log ``val/5deg2cm`` ... and the mean errors."""
        if int(self.val_accuracy.count.sum()) == 0 and not torch.distributed.is_initialized():
            self.val_accuracy.reset()
            return
        res = self.val_accuracy.compute()
        for i, key in enumerate(self.val_accuracy.threshold_keys):
            self.log(f"val/{key}", res["mean_acc"][i].float(), prog_bar=key == "5deg2cm")
        self.log("val/rot_err_deg", res["mean_rot_err"].float())
        self.log("val/trans_err_cm", res["mean_trans_err"].float())
        self.val_accuracy.reset()

    # -- sampling and estimation --------------------------------------------------------------
    @torch.no_grad()
    def sample_candidates(
        self,
        points: Tensor,
        num_candidates: int = 50,
        steps: int = 20,
        x_init: Tensor | None = None,
        t0: float = 0.0,
        integrator: Spec | Callable | None = None,
        use_ema: bool = True,
        generator: torch.Generator | None = None,
        return_path: bool = False,
    ) -> dict[str, Tensor]:
        """K pose candidates per object, integrated from the prior (or from a given pose).

        The point feature is computed once per object; the integration runs batched over
        objects × candidates.

        Args:
            points: Clouds ``(B, N, 3)``.
            num_candidates: K.
            steps: Integration steps from ``t0`` to 1.
            x_init: Optional pose vectors ``(B, D)`` or ``(B, K, D)`` relative to these
                clouds' centroids (see :meth:`encode_pose`); the flow then starts at ``t0``
                from ``x_t0 = t0·x_init + (1 − t0)·ε`` (tracking, method.md).
            t0: Start time (0 with no ``x_init``).
            integrator: Integrator spec or callable (default: this module's).
            use_ema: Use the EMA weights.
            generator: Torch generator for the prior draws.
            return_path: Also return the states at every grid time as ``"path"``
                ``(steps + 1, B, K, D)``.

        Returns:
            ``{"R": (B, K, 3, 3), "t": (B, K, 3), "x": (B, K, D), "feature": (B, F)}`` (the
            encoder feature; + ``"size" (B, 3)`` with a size head, + ``"path"``).
        """
        if x_init is None and t0 != 0.0:
            raise ValueError("t0 > 0 needs x_init, the pose the flow starts from")
        if not 0.0 <= t0 < 1.0:
            raise ValueError(f"t0 must be in [0, 1), got {t0}")
        integ = self._component("integrator", integrator, self.integrator)
        cond, centroid, feature = self.condition(points, use_ema=use_ema, return_feature=True)
        b, k, d = points.shape[0], int(num_candidates), self.pose.dim
        eps = torch.randn(b, k, d, generator=generator, dtype=points.dtype,
                          device=points.device if generator is None else generator.device)
        eps = eps.to(points.device)
        if x_init is not None:
            x_init = x_init.to(points)
            if x_init.dim() == 2:
                x_init = x_init[:, None, :]
            x0 = t0 * x_init + (1.0 - t0) * eps
        else:
            x0 = eps
        out = integ(lambda x, t: self.velocity(x, t, cond, use_ema=use_ema), x0, t0=t0, t1=1.0,
                    steps=int(steps), return_path=return_path)
        path = out if return_path else None
        x = out[-1] if return_path else out
        rotation, translation = self.pose.decode(x, centroid[:, None, :])
        result = {"R": rotation, "t": translation, "x": x, "feature": feature}
        size = self.predict_size(feature, use_ema=use_ema)
        if size is not None:
            result["size"] = size
        if path is not None:
            result["path"] = path
        return result

    @torch.no_grad()
    def estimate(
        self,
        batch: Mapping[str, Any],
        num_candidates: int = 50,
        steps: int = 20,
        aggregator: Spec | Callable | None = None,
        ranker: Spec | Callable | None = None,
        keep_ratio: float | None = None,
        return_candidates: bool = False,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """Poses of a batch of object samples (EMA weights): K candidates, ranked, aggregated.

        Args:
            batch: Object samples; only ``points`` is needed (``R``, ``t``, ``category``,
                ``handle_visible`` too for the ground-truth ``oracle`` ranker).
            num_candidates: K.
            steps: H.
            aggregator: Aggregator spec or callable (default: this module's ``aggregator``).
            ranker: Ranker spec or callable (default: this module's ``ranker``). The
                ``value`` ranker needs a critic, which only PPO checkpoints have.
            keep_ratio: ρ of the ranker (default: this module's ``keep_ratio``).
            return_candidates: Also return ``candidates_R (B, K, 3, 3)`` and
                ``candidates_t (B, K, 3)``.
            generator: Torch generator for the prior draws.

        Returns:
            ``{"R": (B, 3, 3), "t": (B, 3)}`` (+ ``"size" (B, 3)`` with a size head, +
            candidates).
        """
        points = batch["points"].to(self.device)
        agg = self._component("aggregator", aggregator, self.aggregator)
        rank = self._component("ranker", ranker, self.ranker)
        rho = float(self.hparams.keep_ratio if keep_ratio is None else keep_ratio)
        cands = self.sample_candidates(points, num_candidates, steps, generator=generator)
        rot_c, trans_c = cands["R"], cands["t"]
        rotation, translation = rank_and_aggregate(rot_c, trans_c, rank, agg, rho, batch=batch, size=cands.get("size"))
        out = {"R": rotation, "t": translation}
        if "size" in cands:
            out["size"] = cands["size"]
        if return_candidates:
            out["candidates_R"], out["candidates_t"] = rot_c, trans_c
        return out

    @staticmethod
    def _component(kind: str, value: Spec | Callable | None, default: Any) -> Any:
        if value is None:
            return default
        if isinstance(value, (str, Mapping)) or hasattr(value, "items"):
            return build(kind, value)
        return value

    # -- checkpoints --------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Mark the checkpoint as an rfmpose stage-1 checkpoint."""
        checkpoint["rfmpose"] = {"stage": "fm", "version": rfmpose.__version__}
