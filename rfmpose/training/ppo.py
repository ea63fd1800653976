"""Stage 2: PPO refinement of the flow with a two-headed critic (``rfmpose fit stage=ppo``).

Flow sampling is an MDP (method.md, Stage 2): the state is ``s_h = (O, x_h, t_h)``, the action
``a_h ~ N(μ_h, σ² I)`` with ``μ_h = πθ(s_h)`` (the velocity network, initialised from a
stage-1 checkpoint) and the transition ``x_{h+1} = x_h + a_h / H``. Every step is rewarded, for
rotation and translation separately, by how close the end-point estimate
``x̂ = x_{h+1} + (1 − t_{h+1}) a_h`` is to the ground truth:

    r_rot = exp(−ΔR/τ_R) + b·1[ΔR < τ_R],   r_trans = exp(−ΔT/τ_T) + b·1[ΔT < τ_T]

with the symmetry-aware rotation error. A critic with two heads ``V_rot``, ``V_trans`` on
``(point feature, x_h, t_h)`` (and, by default, the cloud seen from the pose ``x_h``: see
:class:`Critic`) gives per-head GAE advantages (γ = 1, λ); their mean, normalised
per minibatch, drives a clipped PPO surrogate. Log-probabilities are means over the pose
dimensions in float32, and the first minibatch of every update must give ratio = 1 exactly
(asserted). At inference the policy mean runs deterministically and the critic, evaluated at
``s_{H−1}``, ranks the candidates before aggregation.

Exploration (``exploration``): the paper's form (``every_step``) draws every action from the
Gaussian, which trains the policy to correct noise that inference never has. The default
(``one_step``) keeps the rollouts on the noise-free path: each group of ``rollouts_per_object``
trajectories shares a prior draw and follows the policy mean except at one random step, where
each draws its action; the actor learns from that step, with the group's mean return from it as
the baseline. The critic then serves ranking alone, so by default it learns only the states
``s_{H−1}`` it ranks at, in passes of its own (``critic_epochs``).

One Lightning ``training_step`` is one PPO update on a batch of objects: a rollout of
``rollouts_per_object`` trajectories each, then ``ppo_epochs`` passes over its transitions in
minibatches, with separate actor and critic optimisers (manual optimisation), gradient
clipping inside the step, an approximate-KL early stop, a critic warm-up and an optional
penalty towards the frozen stage-1 policy's mean action.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

import rfmpose
from rfmpose.errors import UserError
from rfmpose.geometry import rotations as rot
from rfmpose.inference.pipeline import rank_and_aggregate
from rfmpose.metrics.errors import symmetric_mask
from rfmpose.models.velocity import GaussianFourierProjection
from rfmpose.registry import build
from rfmpose.training.fm import FlowMatchingModule, _plain, cfm_loss, ema_step, sample_times

VALUE_TARGETS = ("return", "advantage")
ADVANTAGES = ("joint", "per_head")
REWARD_STEPS = ("every", "final")
EXPLORATIONS = ("every_step", "one_step")
ACTOR_OPTIMIZERS = ("adam", "sgd")
ACTOR_RETURNS = ("sample", "aggregate")
CRITIC_STATES = ("auto", "all", "last")

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class Critic(nn.Module):
    """Two value heads ``V_rot`` and ``V_trans`` on ``(point feature, x_h, t_h)`` and, with
    ``num_points``, the cloud seen from the state's pose.

    A critic that saw only the cloud could not tell the steps of one chain apart, so it gets the
    state ``x_h`` and the time ``t_h`` as well. The global feature is the one the flow samples
    from, so it cannot tell the flow's good candidates from its wrong ones well (a camera seen
    front or back gives the same feature): with ``num_points > 0`` the critic also reads that
    many cloud points mapped into the frame of the pose ``x_h`` decodes to (``local_points``,
    built by :meth:`PPOModule.critic_values`), through a small PointNet (shared per-point MLP,
    max and mean pooling), the way a box-fit check reads them.

    Args:
        feature_dim: Size of the encoder feature.
        pose_dim: Length of the pose vector.
        hidden_dim: Width of the trunk.
        time_embed_dim: Fourier features of t.
        num_points: Cloud points read in the state's frame (0: the paper's critic, none).
        point_dim: Width of the per-point MLP's output.
    """

    def __init__(self, feature_dim: int, pose_dim: int, hidden_dim: int = 256, time_embed_dim: int = 64,
                 num_points: int = 0, point_dim: int = 128) -> None:
        super().__init__()
        if int(num_points) < 0:
            raise ValueError(f"critic_points must be >= 0 (0: no points), got {num_points}")
        self.num_points = int(num_points)
        self.feature_proj = nn.Linear(feature_dim, hidden_dim)
        self.time_embed = GaussianFourierProjection(time_embed_dim, scale=4.0)
        self.state = nn.Sequential(nn.Linear(pose_dim + time_embed_dim, hidden_dim), nn.SiLU())
        self.trunk = nn.Sequential(
            nn.SiLU(), nn.Linear(hidden_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim), nn.SiLU()
        )
        self.heads = nn.Linear(hidden_dim, 2)
        if self.num_points:
            self.point_net = nn.Sequential(nn.Linear(3, 64), nn.SiLU(), nn.Linear(64, point_dim))
            self.point_proj = nn.Linear(2 * point_dim, hidden_dim)

    def condition(self, feature: Tensor) -> Tensor:
        """Per-object part of the first layer, ``(B, hidden)``."""
        return self.feature_proj(feature)

    def select_points(self, points: Tensor) -> Tensor:
        """The ``num_points`` points ``(B, P, 3)`` of clouds ``(B, N, 3)`` the critic reads: an even
        stride through the cloud (the clouds are random subsamples of the crop), deterministic so
        that every candidate of an object is judged on the same points."""
        n = points.shape[1]
        idx = torch.div(torch.arange(self.num_points, device=points.device) * n, self.num_points, rounding_mode="floor")
        return points[:, idx]

    def forward(self, x: Tensor, t: Tensor | float, cond: Tensor, local_points: Tensor | None = None) -> Tensor:
        """Values ``(M, 2)`` = ``[V_rot, V_trans]`` of states ``x (M, D)`` at times ``t`` (``(M,)`` or
        a number), with ``cond`` the rows of :meth:`condition` of their objects ``(M, hidden)`` and,
        when ``num_points > 0``, their objects' selected points in each state's frame
        ``local_points (M, P, 3)`` (scaled by the cloud's mean radius)."""
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device).expand(x.shape[:-1])
        h = self.state(torch.cat([x, self.time_embed(t)], dim=-1)) + cond
        if self.num_points:
            if local_points is None:
                raise ValueError("this critic reads the cloud in each state's frame: pass local_points")
            f = self.point_net(local_points)
            h = h + self.point_proj(torch.cat([f.amax(-2), f.mean(-2)], dim=-1))
        return self.heads(self.trunk(h))


def gaussian_log_prob(action: Tensor, mean: Tensor, sigma: float) -> Tensor:
    """Mean over the last dimension of the log-density of ``N(mean, σ² I)``, in float32."""
    z = (action.float() - mean.float()) / sigma
    return (-0.5 * z.square() - math.log(sigma) - _LOG_SQRT_2PI).mean(-1)


def step_rewards(
    rot_err_deg: Tensor, trans_err_cm: Tensor, tau_rot_deg: float, tau_trans_cm: float, bonus: float
) -> tuple[Tensor, Tensor]:
    """Per-step rewards ``exp(−e/τ) + b·1[e < τ]`` for rotation and translation errors."""
    r_rot = torch.exp(-rot_err_deg / tau_rot_deg) + bonus * (rot_err_deg < tau_rot_deg).to(rot_err_deg.dtype)
    r_trans = torch.exp(-trans_err_cm / tau_trans_cm) + bonus * (trans_err_cm < tau_trans_cm).to(trans_err_cm.dtype)
    return r_rot, r_trans


def gae(rewards: Tensor, values: Tensor, lam: float) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimation with no discount (γ = 1) and ``V(s_H) = 0``.

    Args:
        rewards: ``(..., H)`` reward of each step.
        values: ``(..., H)`` critic values ``V(s_h)`` of the states the steps start from.
        lam: λ.

    Returns:
        ``(advantages, returns)``, each ``(..., H)``, with ``returns = advantages + values``.
    """
    h = rewards.shape[-1]
    next_values = torch.cat([values[..., 1:], torch.zeros_like(values[..., :1])], dim=-1)
    deltas = rewards + next_values - values
    adv = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[..., 0])
    for i in reversed(range(h)):
        running = deltas[..., i] + lam * running
        adv[..., i] = running
    return adv, adv + values


def group_advantages(returns: Tensor, group_size: int) -> Tensor:
    """Returns minus the mean return of their group of ``group_size`` consecutive trajectories.

    Args:
        returns: ``(B, G·K')`` returns, the ``K'`` trajectories of one group adjacent.
        group_size: ``K'``.

    Returns:
        ``(B, G·K')`` advantages; each group's sum to zero.
    """
    b, n = returns.shape
    grouped = returns.view(b, n // group_size, group_size)
    return (grouped - grouped.mean(-1, keepdim=True)).view(b, n)


def explained_variance(pred: Tensor, target: Tensor) -> float:
    """``1 − Var(target − pred) / Var(target)`` (NaN when the target is constant)."""
    var = target.var()
    if var <= 0:
        return float("nan")
    return float(1.0 - (target - pred).var() / var)


class PPOModule(FlowMatchingModule):
    """PPO refinement of a :class:`FlowMatchingModule` policy, with a two-headed critic.

    The stage-1 architecture is rebuilt from its hyper-parameters (``fm``), so
    ``PPOModule.load_from_checkpoint(path)`` needs neither Hydra nor the stage-1 file; the
    weights of a stage-1 checkpoint are loaded by :meth:`from_fm_checkpoint`.

    Args:
        fm: Hyper-parameters of the stage-1 module (its ``hparams``).
        sigma: Standard deviation σ of the Gaussian actions (fixed).
        rollout_steps: Integration steps H of the rollouts.
        rollouts_per_object: Trajectories K' per training object and update.
        ppo_epochs: Passes over each rollout's transitions.
        minibatch_size: Transitions per actor step (0: all of an update's, one step per epoch).
        clip_range: ε of the clipped surrogate.
        gae_lambda: λ of GAE (γ = 1).
        target_kl: Stop an update's epochs once the approximate KL exceeds this (0: never).
        actor_lr: Learning rate of the policy.
        critic_lr: Learning rate of the critic.
        critic_warmup_updates: Updates in which only the critic learns (``every_step`` only:
            ``one_step`` advantages do not use the critic).
        anchor_coef: Weight of ``mean ‖μθ − μ_ref‖²`` towards the frozen stage-1 policy.
        value_target: ``return`` (``Â + V_old``, default) or ``advantage`` (the paper's form).
        value_coef: Weight of the value loss.
        tau_rot_deg: τ_R of the rotation reward (degrees).
        tau_trans_cm: τ_T of the translation reward (cm).
        reward_bonus: b, the bonus inside the threshold.
        train_encoder: Also fine-tune the point encoder (costly on a CPU).
        actor_clip_grad_norm: Gradient-norm clip of the actor.
        critic_clip_grad_norm: Gradient-norm clip of the critic.
        critic_hidden_dim: Width of the critic.
        critic_points: Cloud points the critic reads in each state's frame (0: the paper's
            critic, which sees only the global feature; see :class:`Critic`).
        critic_states: ``last`` (``one_step`` only): the critic learns only the states
            ``s_{H−1}`` it ranks candidates at (``one_step``'s advantages do not read it);
            ``all``: every state of the rollouts (the paper's, needed by GAE); ``auto``
            (default): ``last`` with ``one_step``, ``all`` with ``every_step``.
        critic_epochs: Passes of the critic over an update's states, in minibatches of
            ``critic_minibatch_size``, separate from the actor's steps (0: the paper's form, a
            critic step next to each actor step).
        critic_minibatch_size: States per critic step with ``critic_epochs > 0`` (0: all).
        max_ratio: Stop training with an error if a ratio leaves ``[1/max_ratio, max_ratio]``
            (a numerical guard).
        advantage: ``joint`` (the paper's: ``½(Â_rot + Â_trans)`` weights the log-probability of
            the whole action) or ``per_head`` (``Â_rot`` weights the rotation block's
            log-probability and ``Â_trans`` the translation block's, so neither head's noise
            reaches the other's dimensions).
        reward_steps: ``every`` (the paper's: every step is rewarded for its end-point estimate)
            or ``final`` (only the last step, for the final pose; earlier steps get 0).
        exploration: ``one_step`` (default) or ``every_step`` (the paper's: every action of a
            rollout is drawn from ``N(μ, σ² I)``, GAE advantages). ``one_step``: each group of ``rollouts_per_object`` trajectories
            starts from one prior draw, follows the policy mean except at one random step where
            each draws its action, and the actor learns from that step alone, with the group's
            mean return from it as the baseline. The states are then those of the noise-free
            path inference runs, and return differences within a group come from the one action
            only.
        groups_per_object: With ``one_step``: groups (prior draw and noisy step) per object and
            update; the rollout has ``groups_per_object · rollouts_per_object`` trajectories
            per object.
        actor_optimizer: ``sgd`` (default: plain gradient steps of ``actor_lr`` times the
            gradient) or ``adam`` (the paper's; its per-weight scaling turns the noise of weakly
            determined weights into full-size steps, see docs/results.md).
        actor_return: With ``one_step``: what the actor's advantages measure. ``sample`` (the
            paper's) is the trajectory's own return from its noisy step; ``aggregate`` is the
            reward of the chordal mean of its final pose with the other groups' mean final poses,
            so the actor learns how its candidate moves the averaged estimate that inference
            outputs rather than the candidate alone.
        fm_coef: Weight of the stage-1 flow-matching loss on the update's objects, added to
            every actor step (0: off). Like InstructGPT's "PPO-ptx", it keeps training the flow
            on the data while PPO shapes its samples.
        policy_ema_decay: Decay, per update, of an exponential moving average of the policy
            that inference, validation and tracking use (0: they use the policy itself).
            Rollouts always use the policy. The average keeps what successive updates agree
            on and damps their noise, as the EMA of stage 1 does.
    """

    def __init__(
        self,
        fm: Mapping[str, Any],
        sigma: float = 0.2,
        rollout_steps: int = 20,
        rollouts_per_object: int = 8,
        ppo_epochs: int = 1,
        minibatch_size: int = 0,
        clip_range: float = 0.1,
        gae_lambda: float = 0.95,
        target_kl: float = 0.02,
        actor_lr: float = 0.07,
        critic_lr: float = 1e-3,
        critic_warmup_updates: int = 10,
        anchor_coef: float = 0.0,
        value_target: str = "return",
        value_coef: float = 1.0,
        tau_rot_deg: float = 5.0,
        tau_trans_cm: float = 2.0,
        reward_bonus: float = 1.0,
        train_encoder: bool = False,
        actor_clip_grad_norm: float = 0.35,
        critic_clip_grad_norm: float = 1.0,
        critic_hidden_dim: int = 256,
        critic_points: int = 64,
        critic_states: str = "auto",
        critic_epochs: int = 8,
        critic_minibatch_size: int = 1024,
        max_ratio: float = 100.0,
        advantage: str = "joint",
        reward_steps: str = "every",
        exploration: str = "one_step",
        groups_per_object: int = 4,
        fm_coef: float = 0.0,
        policy_ema_decay: float = 0.0,
        actor_optimizer: str = "sgd",
        actor_return: str = "sample",
    ) -> None:
        fm = dict(_plain(fm))
        # The policy is trained by PPO directly: no EMA copy in this stage.
        super().__init__(**{**fm, "ema_decay": 0.0})
        for name, value, choices in (("value_target", value_target, VALUE_TARGETS), ("reward_steps", reward_steps, REWARD_STEPS),
                                     ("advantage", advantage, ADVANTAGES), ("exploration", exploration, EXPLORATIONS),
                                     ("actor_optimizer", actor_optimizer, ACTOR_OPTIMIZERS),
                                     ("actor_return", actor_return, ACTOR_RETURNS),
                                     ("critic_states", critic_states, CRITIC_STATES)):
            if value not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {value!r}")
        if sigma <= 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        if not 0.0 <= policy_ema_decay < 1.0:
            raise ValueError(f"policy_ema_decay must be in [0, 1), got {policy_ema_decay}")
        if not fm_coef >= 0:
            raise ValueError(f"fm_coef must be >= 0, got {fm_coef}")
        if int(minibatch_size) < 0:
            raise ValueError(f"minibatch_size must be >= 0 (0: all transitions), got {minibatch_size}")
        if critic_states == "last" and exploration != "one_step":
            raise ValueError("critic_states=last needs exploration=one_step (GAE reads the critic at every state)")
        for name, value in (("critic_points", critic_points), ("critic_epochs", critic_epochs),
                            ("critic_minibatch_size", critic_minibatch_size)):
            if int(value) < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if int(groups_per_object) < 1:
            raise ValueError(f"groups_per_object must be >= 1, got {groups_per_object}")
        if actor_return == "aggregate" and exploration != "one_step":
            raise ValueError("actor_return=aggregate needs exploration=one_step (its groups are the candidates)")
        if exploration == "one_step" and int(rollouts_per_object) < 2:
            raise ValueError(f"exploration=one_step needs rollouts_per_object >= 2 (a group baseline), got {rollouts_per_object}")
        self.save_hyperparameters(
            {
                **fm,
                "ema_decay": 0.0,
                "fm": fm,
                "sigma": sigma,
                "rollout_steps": rollout_steps,
                "rollouts_per_object": rollouts_per_object,
                "ppo_epochs": ppo_epochs,
                "minibatch_size": minibatch_size,
                "clip_range": clip_range,
                "gae_lambda": gae_lambda,
                "target_kl": target_kl,
                "actor_lr": actor_lr,
                "critic_lr": critic_lr,
                "critic_warmup_updates": critic_warmup_updates,
                "anchor_coef": anchor_coef,
                "value_target": value_target,
                "value_coef": value_coef,
                "tau_rot_deg": tau_rot_deg,
                "tau_trans_cm": tau_trans_cm,
                "reward_bonus": reward_bonus,
                "train_encoder": train_encoder,
                "actor_clip_grad_norm": actor_clip_grad_norm,
                "critic_clip_grad_norm": critic_clip_grad_norm,
                "critic_hidden_dim": critic_hidden_dim,
                "critic_points": int(critic_points),
                "critic_states": critic_states,
                "critic_epochs": int(critic_epochs),
                "critic_minibatch_size": int(critic_minibatch_size),
                "max_ratio": max_ratio,
                "advantage": advantage,
                "reward_steps": reward_steps,
                "exploration": exploration,
                "groups_per_object": int(groups_per_object),
                "fm_coef": float(fm_coef),
                "policy_ema_decay": float(policy_ema_decay),
                "actor_optimizer": actor_optimizer,
                "actor_return": actor_return,
            }
        )
        self.automatic_optimization = False
        self.ema_net = None
        feature_dim = self.net["encoder"].feature_dim
        self.critic = self._build_critic(int(critic_points))
        # The frozen stage-1 policy: the anchor of the optional penalty.
        self.reference = copy.deepcopy(self.net).requires_grad_(False)
        # What inference runs: the policy, or its moving average.
        self.policy_ema = copy.deepcopy(self.net).requires_grad_(False) if policy_ema_decay > 0 else None
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        self._euler = build("integrator", "euler")

    # -- construction ----------------------------------------------------------------------------
    def _build_critic(self, num_points: int) -> Critic:
        return Critic(self.net["encoder"].feature_dim, self.pose.dim, hidden_dim=int(self.hparams.critic_hidden_dim),
                      num_points=num_points)

    @classmethod
    def from_fm_checkpoint(cls, path: str, **ppo_kwargs: Any) -> "PPOModule":
        """A PPO module whose policy and frozen reference are the stage-1 checkpoint's EMA weights."""
        from pathlib import Path

        from rfmpose.inference.loading import read_checkpoint

        ckpt, _ = read_checkpoint(Path(path).expanduser())
        stage = (ckpt.get("rfmpose") or {}).get("stage")
        if stage != "fm":
            raise UserError(f"init_from={path}: expected a stage=fm checkpoint, got stage {stage!r}")
        try:
            fm_hparams = dict(ckpt["hyper_parameters"])
            state = ckpt["state_dict"]
        except (KeyError, TypeError, ValueError) as exc:
            raise UserError(f"init_from={path}: the stage=fm checkpoint has no usable "
                            f"{exc.args[0] if isinstance(exc, KeyError) else 'hyper-parameters'} "
                            "(expected a checkpoint written by `rfmpose fit stage=fm`)") from None
        module = cls(fm=fm_hparams, **ppo_kwargs)
        prefix = "ema_net." if any(k.startswith("ema_net.") for k in state) else "net."
        weights = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        try:
            module.net.load_state_dict(weights)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[0]
            raise UserError(f"init_from={path}: its weights do not fit its own hyper-parameters ({first})") from None
        module.reference.load_state_dict(weights)
        if module.policy_ema is not None:
            module.policy_ema.load_state_dict(weights)
        return module

    @classmethod
    def from_config(cls, cfg: Any) -> "PPOModule":
        """The module of a composed config with ``stage=ppo`` and ``init_from`` set."""
        c = _plain(cfg)
        init_from = c.get("init_from")
        if not init_from:
            raise UserError("stage=ppo needs init_from=PATH, a stage=fm checkpoint (e.g. RUN/checkpoints/last.ckpt)")
        ppo = dict(c.get("ppo") or {})
        try:
            module = cls.from_fm_checkpoint(str(init_from), **ppo)
        except TypeError as exc:
            raise UserError(f"stage=ppo settings: {exc}") from None
        sampling = c.get("sampling") or {}
        module.hparams.val_num_candidates = int(sampling.get("num_candidates", module.hparams.val_num_candidates))
        module.hparams.val_steps = int(sampling.get("steps", module.hparams.val_steps))
        module.hparams.keep_ratio = float(sampling.get("keep_ratio", module.hparams.keep_ratio))
        return module

    # -- the MDP ---------------------------------------------------------------------------------
    def _features(self, points: Tensor) -> Tensor:
        grad = bool(self.hparams.train_encoder) and torch.is_grad_enabled()
        with torch.set_grad_enabled(grad):
            return self.net["encoder"](points)

    @staticmethod
    def _symmetric_for(batch: Mapping[str, Any]) -> Tensor:
        """Per-object flag: measure rotation about y only (symmetric class or hidden handle)."""
        category = torch.as_tensor(batch["category"])
        handle = batch.get("handle_visible", torch.ones_like(category, dtype=torch.bool))
        return symmetric_mask(category, handle).to(batch["points"].device)

    def _errors(self, x: Tensor, centroid: Tensor, gt_R: Tensor, gt_t: Tensor, symmetric: Tensor) -> tuple[Tensor, Tensor]:
        """Rotation (°) and translation (cm) errors of pose vectors ``x (B, K, D)``."""
        R, t = self.pose.decode(x, centroid[:, None])
        k = x.shape[1]
        rot_err = torch.rad2deg(rot.rotation_error(R, gt_R[:, None].expand(-1, k, 3, 3), symmetric[:, None].expand(-1, k)))
        trans_err = (t - gt_t[:, None]).norm(dim=-1) * 100.0
        return rot_err, trans_err

    @property
    def critic_learns_every_state(self) -> bool:
        """Whether the critic learns (and rollouts evaluate it at) every state, not only ``s_{H−1}``."""
        states = self.hparams.get("critic_states", "auto")
        return states == "all" or (states == "auto" and self.hparams.exploration != "one_step")

    def critic_context(self, feature: Tensor, points: Tensor) -> dict[str, Tensor]:
        """What the critic needs of a batch of objects, from their features ``(B, F)`` and clouds
        ``(B, N, 3)``: its condition ``cond`` and, when it reads points, the selected ``points``,
        the clouds' ``centroid`` and mean radius ``scale``."""
        ctx = {"cond": self.critic.condition(feature)}
        if self.critic.num_points:
            centroid = points.mean(1)
            ctx["points"] = self.critic.select_points(points)
            ctx["centroid"] = centroid
            ctx["scale"] = (points - centroid[:, None]).norm(dim=-1).mean(1).clamp_min(1e-6)
        return ctx

    def critic_values(self, x: Tensor, t: Tensor | float, ctx: Mapping[str, Tensor], obj: Tensor | None = None) -> Tensor:
        """Values ``(..., 2)`` = ``[V_rot, V_trans]`` of states ``x`` at times ``t``: ``(B, K, D)``
        of the ``B`` objects of ``ctx`` (:meth:`critic_context`), or ``(M, D)`` with ``obj (M,)``
        their object indices."""
        if obj is None:
            if x.dim() != 3:
                raise ValueError(f"critic_values: states of shape {tuple(x.shape)} need obj, their object indices")
            b, k = x.shape[:2]
            obj = torch.arange(b, device=x.device).repeat_interleave(k)
        flat = x.reshape(-1, x.shape[-1])
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device).expand(x.shape[:-1]).reshape(-1)
        local = None
        if self.critic.num_points:
            # the cloud in the frame of each state's pose, the view a box-fit check takes
            R, trans = self.pose.decode(flat, ctx["centroid"][obj])
            local = torch.einsum("mji,mnj->mni", R, ctx["points"][obj] - trans[:, None]) / ctx["scale"][obj, None, None]
        return self.critic(flat, t, ctx["cond"][obj], local).view(*x.shape[:-1], 2)

    @torch.no_grad()
    def rollout(self, batch: Mapping[str, Any], generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Sample ``rollouts_per_object`` stochastic trajectories per object of ``batch``.

        With ``exploration=one_step`` the rollout has ``groups_per_object · K'`` trajectories
        per object (the groups' trajectories adjacent) and also returns ``noisy_step (B, G·K')``,
        the one step at which each drew its action.

        Returns a dict of per-step tensors shaped ``(B, K', H, ...)``: states ``x``, times
        ``t``, actions ``a``, log-probs ``logp`` (``(..., 2)``: rotation block, translation
        block; see :meth:`_log_probs`), reference means ``mu_ref``, rewards
        ``r_rot``/``r_trans``, values ``v_rot``/``v_trans`` (NaN
        where ``critic_states=last`` skips them), and per-object ``feature``, plus the
        final rotation and translation errors ``final_rot_err``/``final_trans_err`` ``(B, K')``.
        """
        hp = self.hparams
        points = batch["points"]
        b, k, h, d = points.shape[0], int(hp.rollouts_per_object), int(hp.rollout_steps), self.pose.dim
        one_step = hp.exploration == "one_step"
        groups = int(hp.groups_per_object) if one_step else 1
        feature = self.net["encoder"](points)
        centroid = points.mean(1)
        cond = self.net["velocity"].condition(feature)
        ref_cond = self.reference["velocity"].condition(self.reference["encoder"](points)) if hp.anchor_coef > 0 else None
        critic_ctx = self.critic_context(feature, points)
        all_values = self.critic_learns_every_state
        symmetric = self._symmetric_for(batch)
        if one_step:
            # One prior draw and one noisy step per group; the group's K' trajectories share
            # both, so they agree up to that step and differ by its action alone.
            x = torch.randn(b, groups, d, generator=generator, dtype=points.dtype).to(points.device)
            x = x.repeat_interleave(k, dim=1)
            noisy_step = torch.randint(0, h, (b, groups), generator=generator).to(points.device)
            noisy_step = noisy_step.repeat_interleave(k, dim=1)
            k = groups * k
        else:
            x = torch.randn(b, k, d, generator=generator, dtype=points.dtype).to(points.device)
        xs, ts, acts, logps, mus_ref, rr, rt, vals = [], [], [], [], [], [], [], []
        for step in range(h):
            t_h = step / h
            mu = self.net["velocity"].velocity(x, t_h, cond)
            noise = torch.randn(mu.shape, generator=generator, dtype=mu.dtype).to(mu.device)
            if one_step:
                noise = noise * (noisy_step == step)[..., None].to(noise.dtype)
            a = mu + hp.sigma * noise
            xs.append(x)
            ts.append(torch.full((b, k), t_h, dtype=x.dtype, device=x.device))
            acts.append(a)
            logps.append(self._log_probs(a, mu))
            if ref_cond is not None and one_step:
                # the anchor only needs the reference mean where the actor learns: the noisy step
                mu_ref, rows = torch.zeros_like(mu), (noisy_step == step).nonzero(as_tuple=True)
                if rows[0].numel():
                    mu_ref[rows] = self.reference["velocity"].velocity(x[rows], t_h, ref_cond[rows[0]])
                mus_ref.append(mu_ref)
            elif ref_cond is not None:
                mus_ref.append(self.reference["velocity"].velocity(x, t_h, ref_cond))
            if all_values or step == h - 1:
                vals.append(self.critic_values(x, t_h, critic_ctx))
            else:  # critic_states=last: nothing reads these
                vals.append(torch.full((b, k, 2), float("nan"), dtype=x.dtype, device=x.device))
            x_next = x + a / h
            t_next = (step + 1) / h
            x_hat = x_next + (1.0 - t_next) * a
            e_rot, e_trans = self._errors(x_hat, centroid, batch["R"], batch["t"], symmetric)
            r1, r2 = step_rewards(e_rot, e_trans, hp.tau_rot_deg, hp.tau_trans_cm, hp.reward_bonus)
            if hp.reward_steps == "final" and step < h - 1:
                r1, r2 = torch.zeros_like(r1), torch.zeros_like(r2)
            rr.append(r1)
            rt.append(r2)
            x = x_next
        values = torch.stack(vals, 2)
        out = {
            "x": torch.stack(xs, 2),
            "t": torch.stack(ts, 2),
            "a": torch.stack(acts, 2),
            "logp": torch.stack(logps, 2),
            "r_rot": torch.stack(rr, 2),
            "r_trans": torch.stack(rt, 2),
            "v_rot": values[..., 0],
            "v_trans": values[..., 1],
            "feature": feature,
            "final_rot_err": e_rot,
            "final_trans_err": e_trans,
        }
        if ref_cond is not None:
            out["mu_ref"] = torch.stack(mus_ref, 2)
        if one_step:
            out["noisy_step"] = noisy_step
            if hp.actor_return == "aggregate":
                out["agg_r_rot"], out["agg_r_trans"] = self._aggregate_rewards(x, centroid, batch, symmetric, groups)
        return out

    def _aggregate_rewards(self, x: Tensor, centroid: Tensor, batch: Mapping[str, Any], symmetric: Tensor,
                           groups: int) -> tuple[Tensor, Tensor]:
        """Rewards ``(B, G·K')`` of each trajectory's final pose averaged with the other groups'.

        A group's stand-in candidate is the chordal mean of its ``K'`` final poses; trajectory
        ``i`` of group ``g`` is scored by the projected mean of its own rotation and the other
        ``G − 1`` groups' mean rotation matrices (translations likewise), the estimate that
        ``aggregator=mean`` would output from ``G`` candidates with ``i`` as group ``g``'s.
        """
        hp = self.hparams
        b, n = x.shape[:2]
        R, t = self.pose.decode(x, centroid[:, None])  # (B, n, 3, 3), (B, n, 3)
        k = n // groups
        group_R = R.view(b, groups, k, 3, 3).mean(2)
        group_t = t.view(b, groups, k, 3).mean(2)
        others_R = (group_R.sum(1, keepdim=True) - group_R).repeat_interleave(k, dim=1)  # (B, n, 3, 3)
        others_t = (group_t.sum(1, keepdim=True) - group_t).repeat_interleave(k, dim=1)
        mean_R = rot.project_to_so3((others_R + R) / groups)
        mean_t = (others_t + t) / groups
        rot_err = torch.rad2deg(rot.rotation_error(mean_R, batch["R"][:, None].expand(-1, n, 3, 3), symmetric[:, None].expand(-1, n)))
        trans_err = (mean_t - batch["t"][:, None]).norm(dim=-1) * 100.0
        return step_rewards(rot_err, trans_err, hp.tau_rot_deg, hp.tau_trans_cm, hp.reward_bonus)

    # -- the update ------------------------------------------------------------------------------
    def configure_optimizers(self):
        """Separate optimisers for the actor (policy; Adam or SGD) and the critic (Adam)."""
        actor = list(self.net["velocity"].parameters())
        if self.hparams.train_encoder:
            actor += list(self.net["encoder"].parameters())
        actor_cls = torch.optim.SGD if self.hparams.actor_optimizer == "sgd" else torch.optim.Adam
        return [
            actor_cls(actor, lr=float(self.hparams.actor_lr)),
            torch.optim.Adam(self.critic.parameters(), lr=float(self.hparams.critic_lr)),
        ]

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        """One PPO update: rollout, GAE, ``ppo_epochs`` passes of clipped-surrogate minibatches."""
        self._disable_ddp_gradient_sync()
        stats = self.ppo_update(batch)
        b = batch["points"].shape[0]
        for key, value in stats.items():
            self.log(f"train/{key}", value, batch_size=b, prog_bar=key in ("reward_rot", "approx_kl"))
        # PPO updates done, the x axis of the training curves (global_step counts optimiser steps)
        self.log("train/update", float(self.updates), batch_size=b)

    def ppo_update(self, batch: Mapping[str, Any]) -> dict[str, float]:
        """Run one update on ``batch`` and return its statistics (also usable without a Trainer)."""
        hp = self.hparams
        actor_opt, critic_opt = self._optimizers()
        roll = self.rollout(batch)
        b, k, h = roll["r_rot"].shape
        adv_rot, ret_rot = gae(roll["r_rot"], roll["v_rot"], hp.gae_lambda)
        adv_trans, ret_trans = gae(roll["r_trans"], roll["v_trans"], hp.gae_lambda)
        if hp.value_target == "return":
            tgt_rot, tgt_trans = ret_rot, ret_trans
        else:  # the paper's equation regresses V on the advantage
            tgt_rot, tgt_trans = adv_rot, adv_trans

        n = b * k * h
        device = roll["x"].device
        obj = torch.arange(b, device=device)[:, None, None].expand(b, k, h).reshape(n)
        every_state = {
            "obj": obj,
            "x": roll["x"].reshape(n, -1),
            "t": roll["t"].reshape(n),
            "tgt_rot": tgt_rot.reshape(n),
            "tgt_trans": tgt_trans.reshape(n),
        }
        # the states the critic learns, and its values of them (for the explained variance)
        every = self.critic_learns_every_state
        critic_rows = slice(None) if every else slice(h - 1, None)
        critic_set = every_state if every else {
            "obj": obj.view(b, k, h)[:, :, critic_rows].reshape(-1),
            "x": roll["x"][:, :, critic_rows].reshape(-1, roll["x"].shape[-1]),
            "t": roll["t"][:, :, critic_rows].reshape(-1),
            "tgt_rot": tgt_rot[:, :, critic_rows].reshape(-1),
            "tgt_trans": tgt_trans[:, :, critic_rows].reshape(-1),
        }
        n_critic = critic_set["x"].shape[0]
        if hp.exploration == "one_step":
            actor_set = self.one_step_actor_set(roll)
        else:
            actor_set = {
                **every_state,
                "a": roll["a"].reshape(n, -1),
                "logp": roll["logp"].reshape(n, 2),
                "adv_rot": adv_rot.reshape(n),
                "adv_trans": adv_trans.reshape(n),
            }
            if "mu_ref" in roll:
                actor_set["mu_ref"] = roll["mu_ref"].reshape(n, -1)
        points = batch["points"]
        feature = roll["feature"]
        fm_target = self.encode_pose(batch["R"], batch["t"], points) if hp.fm_coef > 0 else None
        # The warm-up is for GAE's critic; one_step's advantages do not use it.
        train_actor = hp.exploration == "one_step" or int(self.updates) >= int(hp.critic_warmup_updates)
        # 0: every transition of the update in one minibatch
        mb = int(hp.minibatch_size) or (actor_set["x"].shape[0])

        log = {"ratios": [], "clip_fracs": [], "kls": [], "vlosses": [], "plosses": [], "anchors": [], "fm_losses": []}
        stopped_early = False
        separate_critic = int(hp.critic_epochs) > 0
        if separate_critic:
            # The critic's own passes: its states and step count do not depend on the actor's.
            critic_mb = int(hp.critic_minibatch_size) or n_critic
            for epoch in range(int(hp.critic_epochs)):
                perm = torch.randperm(n_critic, device=device)
                for start in range(0, n_critic, critic_mb):
                    self._critic_step(critic_opt, critic_set, perm[start : start + critic_mb], feature, points, log)
        if hp.exploration == "one_step":
            n_actor = actor_set["x"].shape[0]
            if not separate_critic:
                # Critic and actor learn from different transitions: one pass each, the critic
                # in as many steps as the actor takes per epoch.
                critic_mb = math.ceil(n_critic / math.ceil(n_actor / mb))
                for epoch in range(int(hp.ppo_epochs)):
                    perm = torch.randperm(n_critic, device=device)
                    for start in range(0, n_critic, critic_mb):
                        self._critic_step(critic_opt, critic_set, perm[start : start + critic_mb], feature, points, log)
            for epoch in range(int(hp.ppo_epochs) if train_actor else 0):
                perm = torch.randperm(n_actor, device=device)
                for start in range(0, n_actor, mb):
                    first = epoch == 0 and start == 0
                    if self._actor_step(actor_opt, actor_set, perm[start : start + mb], feature, points, first, log, fm_target):
                        stopped_early = True
                        break
                if stopped_early:
                    break
        else:
            for epoch in range(int(hp.ppo_epochs)):
                perm = torch.randperm(n, device=device)
                for start in range(0, n, mb):
                    idx = perm[start : start + mb]
                    if not separate_critic:
                        self._critic_step(critic_opt, critic_set, idx, feature, points, log)
                    if not train_actor:
                        continue
                    if self._actor_step(actor_opt, actor_set, idx, feature, points, epoch == 0 and start == 0, log, fm_target):
                        stopped_early = True
                        break
                if stopped_early:
                    break
        ratios, clip_fracs, kls = log["ratios"], log["clip_fracs"], log["kls"]
        vlosses, plosses, anchors = log["vlosses"], log["plosses"], log["anchors"]
        self.updates += 1
        self.update_policy_ema()

        with torch.no_grad():
            v_all = torch.stack([roll["v_rot"], roll["v_trans"]], -1)[:, :, critic_rows]
            stats = {
                "reward_rot": float(roll["r_rot"].mean()),
                "reward_trans": float(roll["r_trans"].mean()),
                "final_reward_rot": float(roll["r_rot"][..., -1].mean()),
                "final_reward_trans": float(roll["r_trans"][..., -1].mean()),
                "final_rot_err_deg": float(roll["final_rot_err"].median()),
                "final_trans_err_cm": float(roll["final_trans_err"].median()),
                "value_loss": sum(vlosses) / max(len(vlosses), 1),
                "explained_var_rot": explained_variance(v_all[..., 0].flatten(), critic_set["tgt_rot"]),
                "explained_var_trans": explained_variance(v_all[..., 1].flatten(), critic_set["tgt_trans"]),
                "actor_active": float(train_actor),
                "early_stop": float(stopped_early),
            }
            if ratios:
                r = torch.cat(ratios)
                stats.update(
                    ratio_mean=float(r.mean()),
                    ratio_max=float(r.max()),
                    ratio_min=float(r.min()),
                    clip_frac=sum(clip_fracs) / len(clip_fracs),
                    approx_kl=sum(kls) / len(kls),
                    policy_loss=sum(plosses) / len(plosses),
                )
            if anchors:
                stats["anchor"] = sum(anchors) / len(anchors)
            if log["fm_losses"]:
                stats["fm_loss"] = sum(log["fm_losses"]) / len(log["fm_losses"])
        return stats

    def one_step_actor_set(self, roll: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The actor's transitions of a ``one_step`` rollout, flattened to ``(B·G·K', ...)``.

        Each trajectory contributes its noisy step only; its advantage is the return from that
        step (or, with ``actor_return=aggregate``, its aggregate reward) minus its group's mean
        (the group shares the state). Keys: ``obj`` (object index), ``x``, ``t``, ``a``,
        ``logp``, ``adv_rot``, ``adv_trans`` (+ ``mu_ref`` with the anchor).
        """
        b, k, _ = roll["r_rot"].shape
        device = roll["x"].device
        bi, ki, hi = torch.arange(b, device=device)[:, None], torch.arange(k, device=device)[None, :], roll["noisy_step"]
        to_go = lambda r: r.flip(-1).cumsum(-1).flip(-1)[bi, ki, hi]  # noqa: E731
        group = int(self.hparams.rollouts_per_object)
        aggregate = self.hparams.actor_return == "aggregate"
        actor_set = {
            "obj": torch.arange(b, device=device)[:, None].expand(b, k).reshape(-1),
            "x": roll["x"][bi, ki, hi].reshape(b * k, -1),
            "t": roll["t"][bi, ki, hi].reshape(b * k),
            "a": roll["a"][bi, ki, hi].reshape(b * k, -1),
            "logp": roll["logp"][bi, ki, hi].reshape(b * k, 2),
            "adv_rot": group_advantages(roll["agg_r_rot"] if aggregate else to_go(roll["r_rot"]), group).reshape(b * k),
            "adv_trans": group_advantages(roll["agg_r_trans"] if aggregate else to_go(roll["r_trans"]), group).reshape(b * k),
        }
        if "mu_ref" in roll:
            actor_set["mu_ref"] = roll["mu_ref"][bi, ki, hi].reshape(b * k, -1)
        return actor_set

    @staticmethod
    def joint_advantage(data: Mapping[str, Tensor]) -> Tensor:
        """``½(Â_rot + Â_trans)``, the advantage of ``advantage=joint``."""
        return 0.5 * (data["adv_rot"] + data["adv_trans"])

    def update_policy_ema(self) -> None:
        """One step of the policy's moving average towards the policy (no-op without one)."""
        if self.policy_ema is not None:
            ema_step(self.policy_ema, self.net, float(self.hparams.policy_ema_decay))

    def _nets(self, use_ema: bool) -> nn.ModuleDict:
        return self.policy_ema if use_ema and self.policy_ema is not None else self.net

    def _critic_step(self, critic_opt, data: Mapping[str, Tensor], idx: Tensor, feature: Tensor, points: Tensor,
                     log: dict) -> None:
        """One critic gradient step on the states ``idx`` of ``data``."""
        hp = self.hparams
        values = self.critic_values(data["x"][idx], data["t"][idx], self.critic_context(feature, points), obj=data["obj"][idx])
        vloss = (values[:, 0] - data["tgt_rot"][idx]).square().mean() + (values[:, 1] - data["tgt_trans"][idx]).square().mean()
        critic_opt.zero_grad(set_to_none=True)
        self.manual_backward(hp.value_coef * vloss)
        self._average_gradients(critic_opt)
        self._clip(critic_opt, hp.critic_clip_grad_norm)
        critic_opt.step()
        log["vlosses"].append(float(vloss.detach()))

    def _actor_step(
        self, actor_opt, data: Mapping[str, Tensor], idx: Tensor, feature: Tensor, points: Tensor, first: bool, log: dict,
        fm_target: Tensor | None = None,
    ) -> bool:
        """One clipped-surrogate step on the transitions ``idx``; True when the KL stop trips.

        With ``fm_target`` (the objects' pose vectors ``(B, D)``), the step also takes
        ``fm_coef`` times the stage-1 flow-matching loss on fresh (t, x0) draws of all the
        update's objects.
        """
        hp = self.hparams
        o = data["obj"][idx]
        feat = self._features(points)[o] if hp.train_encoder else feature[o]
        mu = self.net["velocity"].velocity(data["x"][idx], data["t"][idx], self.net["velocity"].condition(feat))
        log_ratio = self._log_probs(data["a"][idx], mu) - data["logp"][idx]  # (M, 2)
        if hp.advantage == "joint":
            log_ratio = self._joint(log_ratio)[:, None]
            advs = [self.joint_advantage(data)[idx]]
        else:
            advs = [data["adv_rot"][idx], data["adv_trans"][idx]]
        ratio = log_ratio.exp()
        # Same weights, same inputs on the first minibatch: a ratio other than 1 is a bug in the
        # recomputation (tolerance: float32 rounding of differently batched matmuls, ~1e-6).
        dev = float((ratio.detach() - 1).abs().max()) if first else 0.0
        worst = float(log_ratio.detach().abs().max())
        surrogate = 0.0
        for j, adv in enumerate(advs):
            adv = (adv - adv.mean()) / (adv.std() + 1e-8) if adv.numel() > 1 else adv * 0
            r = ratio[:, j]
            surrogate = surrogate + torch.min(r * adv, r.clamp(1 - hp.clip_range, 1 + hp.clip_range) * adv) / len(advs)
        ploss = -surrogate.mean()
        loss = ploss
        if "mu_ref" in data:
            anchor = (mu - data["mu_ref"][idx]).square().mean()
            loss = loss + hp.anchor_coef * anchor
            log["anchors"].append(float(anchor.detach()))
        if fm_target is not None:
            feat_all = self._features(points) if hp.train_encoder else feature
            fm = self._fm_loss(fm_target, self.net["velocity"].condition(feat_all))
            loss = loss + hp.fm_coef * fm
            log["fm_losses"].append(float(fm.detach()))
        # Decided on every rank together, so that no rank raises while the others wait in the
        # next gradient all-reduce.
        not_one, exploded, nan_loss = self._any_rank([
            dev >= 1e-3,
            not math.isfinite(worst) or worst > math.log(hp.max_ratio),
            not bool(torch.isfinite(loss)),
        ])
        if not_one:
            raise AssertionError(f"PPO ratio on the first minibatch is not 1 (max |ratio − 1| = {dev:.3g})")
        if exploded:
            raise FloatingPointError(
                f"PPO ratio exploded (ratios in [{float(ratio.min()):.3g}, {float(ratio.max()):.3g}], "
                f"allowed [1/{hp.max_ratio:g}, {hp.max_ratio:g}]); lower actor_lr or clip_range. "
                "No checkpoint was written for this update."
            )
        if nan_loss:
            raise FloatingPointError("PPO loss is not finite; no checkpoint was written for this update")
        actor_opt.zero_grad(set_to_none=True)
        self.manual_backward(loss)
        self._average_gradients(actor_opt)
        self._clip(actor_opt, hp.actor_clip_grad_norm)
        actor_opt.step()
        with torch.no_grad():
            # the same on every rank, so that all ranks stop together; mean over the blocks, so
            # that per_head and joint stop at the same KL
            approx_kl = self._all_ranks(((ratio - 1) - log_ratio).mean(-1).mean(), "mean")
        log["ratios"].append(ratio.detach())
        log["clip_fracs"].append(float(((ratio - 1).abs() > hp.clip_range).float().mean()))
        log["kls"].append(approx_kl)
        log["plosses"].append(float(ploss.detach()))
        return bool(hp.target_kl) and approx_kl > hp.target_kl

    def _fm_loss(self, x1: Tensor, cond: Tensor) -> Tensor:
        """The stage-1 CFM loss of the policy on ``repeats`` fresh (t, x0) draws per object."""
        hp = self.hparams
        b, r = x1.shape[0], int(hp.repeats)
        t = sample_times((b, r), hp.time_sampling, hp.logit_normal_mean, hp.logit_normal_std, device=x1.device)
        x0 = torch.randn(b, r, x1.shape[-1], device=x1.device, dtype=x1.dtype)
        return cfm_loss(lambda x, tt: self.net["velocity"].velocity(x, tt, cond), x1, x0, t)

    def _log_probs(self, action: Tensor, mean: Tensor) -> Tensor:
        """Gaussian log-probabilities ``(..., 2)``: means over the rotation and translation blocks."""
        rd = self.pose.rot_dim
        return torch.stack(
            [gaussian_log_prob(action[..., :rd], mean[..., :rd], self.hparams.sigma),
             gaussian_log_prob(action[..., rd:], mean[..., rd:], self.hparams.sigma)],
            dim=-1,
        )

    def _joint(self, block_log_probs: Tensor) -> Tensor:
        """The whole action's mean log-probability from the per-block means ``(..., 2)``."""
        rd, d = self.pose.rot_dim, self.pose.dim
        return (rd * block_log_probs[..., 0] + (d - rd) * block_log_probs[..., 1]) / d

    # -- distributed ----------------------------------------------------------------------------
    # Under DDP, PPO's many backward passes per training_step do not fit DDP's one-backward-per-
    # forward reducer: DDP's gradient sync is switched off (_disable_ddp_gradient_sync) and each optimiser
    # step averages its gradients over the ranks itself (_average_gradients); early-stop and guard decisions use
    # values reduced over the ranks, so every rank takes the same number of steps.
    @staticmethod
    def _world() -> int:
        import torch.distributed as dist

        return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1

    def _all_ranks(self, value: Tensor, op: str) -> float:
        """``value`` reduced over the ranks (``mean`` or ``max``), as a float."""
        if self._world() == 1:
            return float(value)
        import torch.distributed as dist

        v = value.detach().float().clone().reshape(1)
        dist.all_reduce(v, op=dist.ReduceOp.MAX if op == "max" else dist.ReduceOp.SUM)
        return float(v) / (self._world() if op == "mean" else 1)

    def _any_rank(self, flags: list[bool]) -> list[bool]:
        """Each flag OR-ed over the ranks (one all-reduce)."""
        if self._world() == 1:
            return list(flags)
        import torch.distributed as dist

        v = torch.tensor([float(f) for f in flags])
        dist.all_reduce(v, op=dist.ReduceOp.MAX)
        return [bool(x > 0) for x in v]

    def _average_gradients(self, optimizer) -> None:
        world = self._world()
        if world == 1:
            return
        import torch.distributed as dist

        # Every rank runs the same graph, so the same parameters have gradients everywhere.
        params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
        flat = torch.cat([p.grad.reshape(-1) for p in params])
        dist.all_reduce(flat)
        flat /= world
        offset = 0
        for p in params:
            p.grad.copy_(flat[offset : offset + p.numel()].view_as(p))
            offset += p.numel()

    def _disable_ddp_gradient_sync(self) -> None:
        """Switch DDP's own gradient sync off for this training step (Lightning switches it back
        on after every forward, so this runs at the start of each step)."""
        from torch.nn.parallel import DistributedDataParallel

        model = self.trainer.model if self._trainer is not None else None
        if isinstance(model, DistributedDataParallel):
            model.require_backward_grad_sync = False

    def _optimizers(self):
        if self._trainer is not None:
            return self.optimizers()
        if not hasattr(self, "_standalone_opts"):
            self._standalone_opts = self.configure_optimizers()
        return self._standalone_opts

    def _clip(self, optimizer, max_norm: float | None) -> None:
        if not max_norm:
            return
        if self._trainer is not None:
            # Lightning refuses trainer-level clipping under manual optimisation.
            self.clip_gradients(optimizer, gradient_clip_val=float(max_norm), gradient_clip_algorithm="norm")
        else:
            params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
            torch.nn.utils.clip_grad_norm_(params, float(max_norm))

    def manual_backward(self, loss: Tensor, *args: Any, **kwargs: Any) -> None:
        """Lightning's manual backward inside a Trainer, plain ``backward`` outside one."""
        if self._trainer is not None:
            super().manual_backward(loss, *args, **kwargs)
        else:
            loss.backward(*args, **kwargs)

    def configure_gradient_clipping(self, *args: Any, **kwargs: Any) -> None:
        """Clipping happens inside :meth:`training_step`."""

    # -- inference -------------------------------------------------------------------------------
    @torch.no_grad()
    def sample_with_values(
        self, points: Tensor, num_candidates: int = 50, steps: int = 20, generator: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        """K deterministic policy-mean trajectories per object and the critic's values at ``s_{H−1}``.

        Returns:
            ``{"R": (B, K, 3, 3), "t": (B, K, 3), "x": (B, K, D), "v_rot": (B, K),
            "v_trans": (B, K)}`` (+ ``"size" (B, 3)`` with a size head, which this stage keeps
            frozen: its rewards carry no size signal).
        """
        nets = self._nets(use_ema=True)
        feature = nets["encoder"](points)
        cond = nets["velocity"].condition(feature)
        centroid = points.mean(1)
        b, k, d = points.shape[0], int(num_candidates), self.pose.dim
        x = torch.randn(b, k, d, generator=generator, dtype=points.dtype).to(points.device)
        # The MDP's transitions are Euler steps on this grid, and the critic was trained on its
        # states: whatever integrator the config names, the policy is rolled out with Euler.
        path = self._euler(lambda xx, tt: nets["velocity"].velocity(xx, tt, cond), x, 0.0, 1.0, steps=int(steps), return_path=True)
        t_last = (int(steps) - 1) / int(steps)
        values = self.critic_values(path[-2], t_last, self.critic_context(feature, points))
        R, t = self.pose.decode(path[-1], centroid[:, None])
        out = {"R": R, "t": t, "x": path[-1], "v_rot": values[..., 0], "v_trans": values[..., 1]}
        if self.has_size_head:
            # The head is frozen; with a fine-tuned encoder its input would drift, so it then
            # reads the frozen stage-1 encoder it was trained with.
            size_nets = self.reference if self.hparams.train_encoder else nets
            size_feature = size_nets["encoder"](points) if self.hparams.train_encoder else feature
            out["size"] = size_nets["size"](size_feature)
        return out

    @torch.no_grad()
    def estimate(
        self,
        batch: Mapping[str, Any],
        num_candidates: int = 50,
        steps: int = 20,
        aggregator: Any = None,
        ranker: Any = None,
        keep_ratio: float | None = None,
        return_candidates: bool = False,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """Poses of a batch: K policy-mean candidates, ranked (by the critic by default), aggregated.

        Args:
            batch: Object samples (``points``; ground truth too for the ``oracle`` ranker).
            num_candidates: K.
            steps: H.
            aggregator: Aggregator spec or callable (default: ``markley``, this module's).
            ranker: Ranker spec or callable (default: ``value``).
            keep_ratio: ρ (default: this module's).
            return_candidates: Also return the candidates and their values.
            generator: Torch generator of the prior draws.

        Returns:
            ``{"R": (B, 3, 3), "t": (B, 3)}`` (+ ``candidates_R``, ``candidates_t``,
            ``candidates_v_rot``, ``candidates_v_trans``).
        """
        points = batch["points"].to(self.device)
        agg = self._component("aggregator", aggregator, self.aggregator)
        rank = self._component("ranker", ranker, self._value_ranker())
        rho = float(self.hparams.keep_ratio if keep_ratio is None else keep_ratio)
        cands = self.sample_with_values(points, num_candidates, steps, generator=generator)
        rotation, translation = rank_and_aggregate(
            cands["R"], cands["t"], rank, agg, rho, cands["v_rot"], cands["v_trans"], batch, size=cands.get("size")
        )
        out = {"R": rotation, "t": translation}
        if "size" in cands:
            out["size"] = cands["size"]
        if return_candidates:
            out.update(
                candidates_R=cands["R"], candidates_t=cands["t"],
                candidates_v_rot=cands["v_rot"], candidates_v_trans=cands["v_trans"],
            )
        return out

    def _value_ranker(self):
        if not hasattr(self, "_default_value_ranker"):
            self._default_value_ranker = build("ranker", "value")
        return self._default_value_ranker

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        """Accuracy of the policy mean with value ranking + Markley averaging."""
        out = self.estimate(batch, num_candidates=int(self.hparams.val_num_candidates), steps=int(self.hparams.val_steps))
        self.val_accuracy.update(out, batch)
        self._log_size_error(out, batch)

    def on_validation_epoch_end(self) -> None:
        """The accuracies (as in stage 1) and ``val/update``, the PPO updates done so far."""
        super().on_validation_epoch_end()
        self.log("val/update", float(self.updates))

    # -- checkpoints -----------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Mark the checkpoint as an rfmpose stage-2 checkpoint."""
        checkpoint["rfmpose"] = {"stage": "ppo", "version": rfmpose.__version__}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Checkpoints from before one-step exploration (no ``exploration`` hyper-parameter)
        were trained with ``every_step``, those from before plain-gradient steps (no
        ``actor_optimizer``) with Adam, and those from before the point-reading critic (no
        ``critic_points``) have the paper's critic: their hyper-parameters say so."""
        saved = checkpoint.get("hyper_parameters") or {}
        if "exploration" not in saved:
            self.hparams.exploration = "every_step"
        saved_optimizer = saved.get("actor_optimizer", "adam")
        if self._trainer is not None and saved_optimizer != self.hparams.actor_optimizer:
            # resuming: the optimiser was built from the current settings and cannot take the
            # other kind's state
            raise UserError(f"stage.resume: the run was trained with ppo.actor_optimizer={saved_optimizer}, "
                            f"this config says {self.hparams.actor_optimizer}; pass the settings the run started "
                            "with (docs/training.md, resuming)")
        self.hparams.actor_optimizer = saved_optimizer
        # Checkpoints from before the point-reading critic have the paper's critic.
        saved_points = int(saved.get("critic_points", 0))
        if saved_points != int(self.hparams.critic_points):
            if self._trainer is not None:
                hint = " ppo.critic_epochs=0 ppo.critic_states=all" if "critic_points" not in saved else ""
                raise UserError(f"stage.resume: the run's critic reads ppo.critic_points={saved_points}{hint}, this config "
                                f"says {self.hparams.critic_points}; pass the settings the run started with "
                                "(docs/training.md, resuming)")
            self.hparams.critic_points = saved_points
            self.critic = self._build_critic(saved_points)
