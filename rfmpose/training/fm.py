"""The stage-1 recipe: conditional flow matching over pose vectors (``rfmpose fit stage=fm``).

:class:`FlowMatchingModule` trains a :class:`~rfmpose.models.pose_model.PoseModel` (``net``)
and keeps an exponential moving average of it (``ema_net``), which validation, checkpoints'
inference weights and stage 2 use. It is built from the model's plain ``spec`` and the typed
settings of :mod:`rfmpose.training.settings`, so ``save_hyperparameters`` stores plain values and
``FlowMatchingModule.load_from_checkpoint(path)`` needs no Hydra (for checkpoints of this layout;
:func:`rfmpose.inference.checkpoints.load_pose_model` reads every version for inference).

Training (docs/concepts.md): straight paths ``x_t = (1 − t) x0 + t x1`` from ``x0 ~ N(0, I)`` to
the data pose ``x1``, target velocity ``u = x1 − x0``, loss ``E‖Γθ(x_t, t | O) − u‖²``. Each
object is encoded once and gets ``repeats`` (t, x0) draws; the feature part of the first head
layer is computed once per object too.

Validation samples K candidates per object with the EMA weights, ranks and averages them as the
``validation`` settings say (chordal mean of all by default) and logs the NOCS accuracies
``val/5deg2cm`` ... (category-averaged) and the mean errors.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from rfmpose.config import to_plain
from rfmpose.errors import UserError
from rfmpose.inference.settings import from_config
from rfmpose.models.pose_model import PoseModel
from rfmpose.registry import register, split_spec
from rfmpose.training.recipe import Recipe, lr_factor
from rfmpose.training.settings import LossSettings, OptimSettings, as_dict, settings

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
    raise ValueError(f"unknown time_sampling {method!r}; expected uniform or logit_normal")


@register("recipe", "fm")
class FlowMatchingModule(Recipe):
    """Flow-matching pretraining of a :class:`~rfmpose.models.pose_model.PoseModel` (``stage=fm``).

    Args:
        model: Keyword arguments of :class:`~rfmpose.models.pose_model.PoseModel` (its spec:
            ``encoder``, ``pose``, ``velocity``, ``size_head``, ``integrator``, ``cloud_filter``).
        loss: :class:`~rfmpose.training.settings.LossSettings` or a mapping of them.
        optim: :class:`~rfmpose.training.settings.OptimSettings` or a mapping of them.
        validation: :class:`~rfmpose.inference.settings.InferenceSettings` of validation, or a mapping.
        num_points: Points per cloud of the training data (stored for the Python API).
    """

    stage = "fm"

    def __init__(self, model: Mapping[str, Any] | None = None, loss: Any = None, optim: Any = None,
                 validation: Any = None, num_points: int | None = None) -> None:
        super().__init__()
        self.loss_settings = settings(LossSettings, loss, "loss")
        self.optim_settings = settings(OptimSettings, optim, "optim")
        self.setup_validation(validation)
        self.net = PoseModel(**dict(to_plain(model or {})))
        self.ema_net = copy.deepcopy(self.net).requires_grad_(False)
        # Everything stored is plain Python, so checkpoints load with weights_only=True.
        self.save_hyperparameters({"model": self.net.spec, "loss": as_dict(self.loss_settings),
                                   "optim": as_dict(self.optim_settings), "validation": self.validation.as_dict(),
                                   "num_points": num_points})
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))

    @classmethod
    def from_config(cls, cfg: Any) -> "FlowMatchingModule":
        """The module of a composed config: the ``encoder``, ``pose``, ``integrator`` and
        ``ranker`` groups, the ``model``, ``loss``, ``optim`` and ``val`` sections of ``stage=fm``
        and ``sampling`` for validation's K, H and ρ."""
        c = to_plain(cfg)
        model = c.get("model") or {}
        spec = dict(encoder=c["encoder"], pose=c["pose"], velocity=model.get("velocity"),
                    size_head=model.get("size_head"), integrator=c.get("integrator", "euler"),
                    cloud_filter=c.get("cloud_filter") or "none")
        val = c.get("val") or {}
        validation = from_config(c, **{key: val[key] for key in ("ranker", "aggregator") if val.get(key)})
        module = cls(spec, loss=c.get("loss"), optim=c.get("optim"), validation=validation,
                     num_points=(c.get("data") or {}).get("num_points"))
        if c.get("init_from"):
            module.start_from(str(c["init_from"]))
        return module

    def start_from(self, path: str) -> None:
        """Start training from the networks of the stage-1 checkpoint ``path`` (``init_from=``):
        its inference weights go into both the trained and the moving-average networks.

        Raises:
            UserError: The file is not a stage-1 checkpoint, or its networks have other shapes.
        """
        from rfmpose.inference.checkpoints import load_pose_model

        source, _ = load_pose_model(path, expect_stage="fm", option="init_from")
        if (source.size is None) != (self.net.size is None):
            has = "has no size head" if source.size is None else "has a size head"
            raise UserError(f"init_from={path} {has} and this run's model {'has' if self.net.size is not None else 'has not'} "
                            "one (model.size_head); they must match")
        theirs, ours = (split_spec(net.spec["encoder"])[0] for net in (source, self.net))
        if theirs != ours:  # options of the same encoder (chunk_size, widths) are checked by the shapes below
            raise UserError(f"init_from={path}: its encoder is {theirs}, this run's {ours}; they must match "
                            f"(add encoder={theirs} and its options, or experiment=bundled for the bundled model)")
        try:
            for net in (self.net, self.ema_net):
                net.copy_networks(source)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[1:2] or [str(exc)]
            raise UserError(f"init_from={path}: its networks do not fit this run's (encoder, pose, velocity "
                            f"and size head must match): {first[0].strip()}") from None

    @property
    def validated_net(self) -> PoseModel:
        """Validation scores the weights inference uses (:attr:`inference_net`)."""
        return self.inference_net

    @property
    def inference_net(self) -> PoseModel:
        """The weights inference uses: the moving average (or the weights, without one)."""
        return self.ema_net if self.optim_settings.ema_decay > 0 else self.net

    # -- training -----------------------------------------------------------------------------
    def losses(self, batch: Mapping[str, Any], net: PoseModel | None = None) -> dict[str, Tensor]:
        """``{"cfm": ..., ["size": ...,] "total": cfm + size_weight · size}`` of a batch for
        ``net`` (default: the trained weights), with ``repeats`` (t, x0) draws per object."""
        net, s = net or self.net, self.loss_settings
        points = net.observe(batch["points"])[0]
        x1 = net.encode_pose(batch["R"], batch["t"], points)
        feature = net.encoder(points)
        cond = net.velocity.condition(feature)
        b, r, d = x1.shape[0], int(s.repeats), x1.shape[-1]
        t = sample_times((b, r), s.time_sampling, s.logit_normal_mean, s.logit_normal_std, device=x1.device)
        x0 = torch.randn(b, r, d, device=x1.device, dtype=x1.dtype)
        out = {"cfm": cfm_loss(lambda x, tt: net.velocity.velocity(x, tt, cond), x1, x0, t)}
        out["total"] = out["cfm"]
        if net.size is not None:
            out["size"] = net.size.loss(feature, batch["size"])
            out["total"] = out["cfm"] + float(s.size_weight) * out["size"]
        return out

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
        """Clip by norm at ``optim.clip_grad_norm`` unless the trainer sets its own clipping."""
        if gradient_clip_val is not None:
            super().configure_gradient_clipping(optimizer, gradient_clip_val, gradient_clip_algorithm)
        elif self.optim_settings.clip_grad_norm:
            self.clip_gradients(optimizer, gradient_clip_val=float(self.optim_settings.clip_grad_norm),
                                gradient_clip_algorithm="norm")

    def on_before_optimizer_step(self, optimizer) -> None:
        """Log the gradient norm (before clipping) every ``log_every_n_steps``."""
        if self.trainer is not None and self.global_step % max(self.trainer.log_every_n_steps, 1) == 0:
            grads = [p.grad for p in self.net.parameters() if p.grad is not None]
            if grads:
                self.log("train/grad_norm", torch.linalg.vector_norm(torch.stack([g.norm() for g in grads])))

    def optimizer_step(self, *args: Any, **kwargs: Any) -> None:
        """The optimiser step, then the EMA update (here rather than in ``on_train_batch_end``,
        which runs after the callbacks', so a checkpoint saved there has the updated EMA)."""
        super().optimizer_step(*args, **kwargs)
        self.update_ema()

    @torch.no_grad()
    def update_ema(self) -> None:
        """One EMA update of :attr:`ema_net` towards :attr:`net`."""
        decay = float(self.optim_settings.ema_decay)
        if decay <= 0:
            return
        n = int(self.ema_updates)
        if self.optim_settings.ema_warmup:
            decay = min(decay, (1.0 + n) / (10.0 + n))
        ema_step(self.ema_net, self.net, decay)
        self.ema_updates += 1

    def configure_optimizers(self):
        """Adam/AdamW with warm-up then exponential or cosine decay, stepped every batch."""
        o = self.optim_settings
        opt = _OPTIMIZERS[o.optimizer](self.net.parameters(), lr=o.lr, betas=tuple(o.betas), weight_decay=o.weight_decay)
        total = o.total_steps
        if total is None and o.schedule == "cosine" and self.trainer is not None:
            total = int(self.trainer.estimated_stepping_batches)
        kw = dict(warmup_steps=o.warmup_steps, schedule=o.schedule, decay_rate=o.decay_rate,
                  decay_steps=o.decay_steps, min_lr_ratio=o.min_lr_ratio, total_steps=total)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: lr_factor(step, **kw))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    # -- validation and checkpoints -----------------------------------------------------------
    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        """The EMA model's loss and estimates (K candidates, ranked, aggregated)."""
        net = self.inference_net
        self.log("val/loss", self.losses(batch, net)["total"], batch_size=batch["points"].shape[0], sync_dist=True)
        super().validation_step(batch, batch_idx)
