"""The stage-2 recipe: PPO refinement of the flow with a two-headed critic (``rfmpose fit stage=ppo``).

One Lightning ``training_step`` is one PPO update on a batch of objects, read top to bottom:

1. **rollout**: the exploration strategy (:mod:`rfmpose.training.ppo.exploration`) draws the
   policy's trajectories and returns the actor's transitions with their advantages and the
   critic's states with their targets;
2. **critic fitting**: ``critic_epochs`` passes over the critic's states in minibatches;
3. **actor epochs**: ``ppo_epochs`` passes of the clipped surrogate over the actor's transitions,
   with the joint advantage ``½(Â_rot + Â_trans)`` normalised per minibatch and an
   approximate-KL early stop.

Both learners go through the one minibatch loop :func:`minibatches` and the one optimiser step
:meth:`PPOModule._step`; separate optimisers (manual optimisation), gradient clipping inside the
step. Log-probabilities are means over the pose dimensions in float32, and the first minibatch
of every update must give ratio = 1 (asserted). The policy, the critic and the size head live in
one :class:`~rfmpose.models.pose_model.PoseModel` (``self.net``), which inference then uses as it
is: candidates from the policy mean, ranked by the critic at ``s_{H−1}``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping
from typing import Any

import torch
from torch import Tensor

from rfmpose.config import to_plain
from rfmpose.errors import UserError
from rfmpose.inference.pipeline import build_component
from rfmpose.inference.settings import from_config
from rfmpose.models.pose_model import PoseModel
from rfmpose.registry import register
from rfmpose.training import distributed
from rfmpose.training.ppo.exploration import Rollout
from rfmpose.training.ppo.objectives import action_sigma, explained_variance, gaussian_log_prob
from rfmpose.training.recipe import Recipe
from rfmpose.training.settings import PPOSettings, as_dict, settings

#: PPO settings a resumed run must share with its checkpoint (they shape the weights or the
#: optimiser state).
RESUME_FIXED = ("critic_points", "critic_hidden_dim", "actor_optimizer", "train_encoder")


def minibatches(n: int, size: int, epochs: int, device: Any = None) -> Iterator[tuple[bool, Tensor]]:
    """``(first, indices)`` of ``epochs`` shuffled passes over ``n`` items in chunks of ``size``
    (0: all at once); ``first`` marks the first minibatch of the first pass."""
    size = int(size) or n
    for epoch in range(int(epochs)):
        perm = torch.randperm(n, device=device)
        for start in range(0, n, size):
            yield epoch == 0 and start == 0, perm[start : start + size]


@register("recipe", "ppo")
class PPOModule(Recipe):
    """PPO refinement of a stage-1 model's velocity field, with a two-headed critic (``stage=ppo``).

    Build it with :meth:`from_fm_checkpoint` (or :meth:`from_config`); the constructor takes the
    stage-1 model's ``spec``, so ``PPOModule.load_from_checkpoint(path)`` needs neither Hydra nor
    the stage-1 file (for checkpoints of this layout; ``load_pose_model`` reads every version).

    Args:
        model: The stage-1 :attr:`PoseModel.spec`; the critic and Euler integration are added.
        ppo: :class:`~rfmpose.training.settings.PPOSettings` or a mapping of them.
        validation: :class:`~rfmpose.inference.settings.InferenceSettings` of validation, or a mapping.
        num_points: Points per cloud of the training data (stored for the Python API).
    """

    stage = "ppo"

    def __init__(self, model: Mapping[str, Any], ppo: Any = None, validation: Any = None,
                 num_points: int | None = None) -> None:
        super().__init__()
        val = self.setup_validation(validation)
        s = settings(PPOSettings, ppo, "ppo")
        if s.rollout_steps is None:  # the inference H
            s = dataclasses.replace(s, rollout_steps=val.steps)
        spec = dict(to_plain(model))
        spec.update(integrator="euler", critic={"hidden_dim": int(s.critic_hidden_dim), "num_points": int(s.critic_points)},
                    size_encoder=bool(s.train_encoder and spec.get("size_head") is not None))
        self.net = PoseModel(**spec)
        self.save_hyperparameters({"model": self.net.spec, "ppo": as_dict(s), "validation": val.as_dict(),
                                   "num_points": num_points})
        self.settings = s
        self.exploration = build_component("exploration", s.exploration)
        self.exploration.check(s)
        self.automatic_optimization = False
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))

    # -- construction ----------------------------------------------------------------------------
    @classmethod
    def from_fm_checkpoint(cls, path: str, validation: Any = None, cloud_filter: Any = None,
                           **ppo: Any) -> "PPOModule":
        """A module whose policy starts as the stage-1 checkpoint's (EMA) networks, with
        ``cloud_filter`` (a spec; None: the checkpoint's own) in front of them.

        Raises:
            UserError: The file is not a readable stage-1 checkpoint.
        """
        from rfmpose.inference.checkpoints import load_pose_model

        fm, meta = load_pose_model(path, expect_stage="fm", option="init_from")
        spec = fm.spec if cloud_filter is None else {**fm.spec, "cloud_filter": cloud_filter}
        module = cls(spec, ppo=ppo, validation=validation, num_points=meta.get("num_points"))
        module.net.copy_networks(fm)
        return module

    @classmethod
    def from_config(cls, cfg: Any) -> "PPOModule":
        """The module of a composed config with ``stage=ppo`` and ``init_from`` set."""
        c = to_plain(cfg)
        if not c.get("init_from"):
            raise UserError("stage=ppo needs init_from=PATH, a stage=fm checkpoint (e.g. RUN/checkpoints/last.ckpt)")
        return cls.from_fm_checkpoint(str(c["init_from"]), validation=from_config(c), cloud_filter=c.get("cloud_filter"),
                                      **(c.get("ppo") or {}))

    def configure_optimizers(self):
        """Separate optimisers for the actor (velocity field, and encoder with ``train_encoder``;
        SGD or Adam) and the critic (Adam)."""
        s = self.settings
        actor = list(self.net.velocity.parameters()) + (list(self.net.encoder.parameters()) if s.train_encoder else [])
        actor_cls = torch.optim.SGD if s.actor_optimizer == "sgd" else torch.optim.Adam
        return [actor_cls(actor, lr=float(s.actor_lr)), torch.optim.Adam(self.net.critic.parameters(), lr=float(s.critic_lr))]

    # -- one update -------------------------------------------------------------------------------
    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        """One PPO update (:meth:`ppo_update`) and its statistics in the logs."""
        distributed.disable_ddp_gradient_sync(self._trainer)
        stats = self.ppo_update({**batch, "points": self.net.observe(batch["points"])[0]})
        b = batch["points"].shape[0]
        for key, value in stats.items():
            self.log(f"train/{key}", value, batch_size=b, prog_bar=key in ("reward_rot", "approx_kl"))
        # PPO updates done, the x axis of the training curves (global_step counts optimiser steps)
        self.log("train/update", float(self.updates), batch_size=b)

    def ppo_update(self, batch: Mapping[str, Any]) -> dict[str, float]:
        """Rollout, critic fitting and actor epochs on ``batch``; returns the update's statistics
        (also usable without a Trainer)."""
        actor_opt, critic_opt = self._optimizers()
        rollout = self.exploration.rollout(self.net, batch, self.settings)
        log: dict[str, list] = {"vlosses": [], "ratios": [], "clip_fracs": [], "kls": [], "plosses": []}
        self.fit_critic(rollout, batch["points"], critic_opt, log)
        train_actor = (not self.exploration.advantages_read_critic
                       or int(self.updates) >= int(self.settings.critic_warmup_updates))
        stopped = self.train_actor(rollout, batch["points"], actor_opt, log) if train_actor else False
        self.updates += 1
        return self._update_stats(rollout, log, train_actor, stopped)

    def fit_critic(self, rollout: Rollout, points: Tensor, optimizer: Any, log: dict) -> None:
        """``critic_epochs`` passes of value regression over the rollout's critic states."""
        s, data = self.settings, rollout.critic
        for _, idx in minibatches(data["x"].shape[0], s.critic_minibatch_size, s.critic_epochs, points.device):
            ctx = self.net.critic_context(rollout.feature, points)
            values = self.net.critic_values(data["x"][idx], data["t"][idx], ctx, obj=data["obj"][idx])
            loss = (values - data["target"][idx]).square().mean(0).sum()
            self._step(optimizer, loss, s.critic_clip_grad_norm)
            log["vlosses"].append(float(loss.detach()))

    def train_actor(self, rollout: Rollout, points: Tensor, optimizer: Any, log: dict) -> bool:
        """``ppo_epochs`` passes of the clipped surrogate; True if the KL stop ended them early."""
        s, data = self.settings, rollout.actor
        for first, idx in minibatches(data["x"].shape[0], s.minibatch_size, s.ppo_epochs, points.device):
            if self._actor_step(data, idx, rollout.feature, points, first, optimizer, log):
                return True
        return False

    def _actor_step(self, data: Mapping[str, Tensor], idx: Tensor, feature: Tensor, points: Tensor, first: bool,
                    optimizer: Any, log: dict) -> bool:
        """One clipped-surrogate step on the transitions ``idx``; True when the KL stop trips."""
        s, obj = self.settings, data["obj"][idx]
        feat = self.net.encoder(points)[obj] if s.train_encoder else feature[obj]
        mu = self.net.velocity.velocity(data["x"][idx], data["t"][idx], self.net.velocity.condition(feat))
        log_ratio = gaussian_log_prob(data["a"][idx], mu, action_sigma(s, data["t"][idx])) - data["logp"][idx]
        ratio = log_ratio.exp()
        adv = data["adv"][idx]
        adv = (adv - adv.mean()) / (adv.std() + 1e-8) if adv.numel() > 1 else adv * 0
        loss = -torch.min(ratio * adv, ratio.clamp(1 - s.clip_range, 1 + s.clip_range) * adv).mean()
        self._check_ratios(ratio, log_ratio, loss, first)
        self._step(optimizer, loss, s.actor_clip_grad_norm)
        with torch.no_grad():
            # the same on every rank, so that all ranks stop together
            approx_kl = distributed.all_ranks(((ratio - 1) - log_ratio).mean(), "mean")
        log["ratios"].append(ratio.detach())
        log["clip_fracs"].append(float(((ratio - 1).abs() > s.clip_range).float().mean()))
        log["kls"].append(approx_kl)
        log["plosses"].append(float(loss.detach()))
        return bool(s.target_kl) and approx_kl > s.target_kl

    def _check_ratios(self, ratio: Tensor, log_ratio: Tensor, loss: Tensor, first: bool) -> None:
        """The numerical guards, decided on every rank together (so that no rank raises while
        the others wait in the next all-reduce)."""
        # Same weights, same inputs on the first minibatch: a ratio other than 1 is a bug in the
        # recomputation (tolerance: float32 rounding of differently batched matmuls, ~1e-6).
        dev = float((ratio.detach() - 1).abs().max()) if first else 0.0
        worst = float(log_ratio.detach().abs().max())
        not_one, exploded, nan_loss = distributed.any_rank([
            dev >= 1e-3, not math.isfinite(worst) or worst > math.log(self.settings.max_ratio),
            not bool(torch.isfinite(loss))])
        if not_one:
            raise AssertionError(f"PPO ratio on the first minibatch is not 1 (max |ratio − 1| = {dev:.3g})")
        if exploded:
            raise FloatingPointError(
                f"PPO ratio exploded (ratios in [{float(ratio.min()):.3g}, {float(ratio.max()):.3g}], allowed "
                f"[1/{self.settings.max_ratio:g}, {self.settings.max_ratio:g}]); lower ppo.actor_lr or ppo.clip_range. "
                "No checkpoint was written for this update.")
        if nan_loss:
            raise FloatingPointError("PPO loss is not finite; no checkpoint was written for this update")

    def _step(self, optimizer: Any, loss: Tensor, max_norm: float | None) -> None:
        """Zero, backward, average over the ranks, clip, step."""
        optimizer.zero_grad(set_to_none=True)
        self.manual_backward(loss)
        distributed.average_gradients(optimizer)
        if max_norm and self._trainer is not None:
            # Lightning refuses trainer-level clipping under manual optimisation
            self.clip_gradients(optimizer, gradient_clip_val=float(max_norm), gradient_clip_algorithm="norm")
        elif max_norm:
            params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
            torch.nn.utils.clip_grad_norm_(params, float(max_norm))
        optimizer.step()

    def _update_stats(self, rollout: Rollout, log: dict, train_actor: bool, stopped: bool) -> dict[str, float]:
        target, values = rollout.critic["target"], rollout.old_values
        stats = dict(rollout.stats)
        stats.update(value_loss=sum(log["vlosses"]) / max(len(log["vlosses"]), 1),
                     explained_var_rot=explained_variance(values[:, 0], target[:, 0]),
                     explained_var_trans=explained_variance(values[:, 1], target[:, 1]),
                     actor_active=float(train_actor), early_stop=float(stopped))
        if log["ratios"]:
            r = torch.cat(log["ratios"])
            stats.update(ratio_mean=float(r.mean()), ratio_max=float(r.max()), ratio_min=float(r.min()),
                         clip_frac=sum(log["clip_fracs"]) / len(log["clip_fracs"]),
                         approx_kl=sum(log["kls"]) / len(log["kls"]), policy_loss=sum(log["plosses"]) / len(log["plosses"]))
        return stats

    # -- outside a Trainer ------------------------------------------------------------------------
    def _optimizers(self):
        if self._trainer is not None:
            return self.optimizers()
        if not hasattr(self, "_standalone_optimizers"):
            self._standalone_optimizers = self.configure_optimizers()
        return self._standalone_optimizers

    def manual_backward(self, loss: Tensor, *args: Any, **kwargs: Any) -> None:
        """Lightning's manual backward inside a Trainer, plain ``backward`` outside one."""
        if self._trainer is not None:
            super().manual_backward(loss, *args, **kwargs)
        else:
            loss.backward(*args, **kwargs)

    # -- validation and checkpoints ---------------------------------------------------------------
    def on_validation_epoch_end(self) -> None:
        """The accuracies (as in stage 1) and ``val/update``, the PPO updates done so far."""
        super().on_validation_epoch_end()
        self.log("val/update", float(self.updates))

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Resuming: refuse settings that do not fit the checkpoint, and read checkpoints written
        before the model/recipe split (their critic was ``critic.*``, their parts other names)."""
        from rfmpose.inference.migration import legacy_ppo_settings, upgrade_ppo_state

        saved = legacy_ppo_settings(checkpoint.get("hyper_parameters") or {})
        for key in RESUME_FIXED:
            if key in saved and saved[key] != getattr(self.settings, key):
                raise UserError(f"stage.resume: the run was trained with ppo.{key}={saved[key]}, this config says "
                                f"{getattr(self.settings, key)}; pass the settings the run started with "
                                "(docs/training.md, resuming)")
        checkpoint["state_dict"] = upgrade_ppo_state(checkpoint["state_dict"], for_inference=False,
                                                     size_encoder=self.net.size_encoder is not None)
