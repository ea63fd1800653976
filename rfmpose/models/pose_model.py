"""The RFM-Pose model: its networks and how they turn a point cloud into poses.

:class:`PoseModel` is the one ``nn.Module`` behind every use of a trained model: the stage-1
recipe (:mod:`rfmpose.training.fm`) trains its encoder, velocity field and size head, the
stage-2 recipe (:mod:`rfmpose.training.ppo`) refines its velocity field and trains its critic,
and inference (:class:`rfmpose.PoseEstimator`, ``rfmpose eval``/``predict``/``track``) calls
:meth:`PoseModel.sample` and :meth:`PoseModel.estimate`. It is built from a plain ``spec``
(component names and sizes), which checkpoints store, so loading needs no Hydra
(:func:`rfmpose.inference.checkpoints.load_pose_model`).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from rfmpose.config import to_plain
from rfmpose.inference.confidence import confidence_features
from rfmpose.inference.pipeline import (build_component, build_ranker, learned_scores, rank_candidates,
                                        reads_learned_scores)
from rfmpose.models import encoders as _encoders  # noqa: F401  (registers the encoders)
from rfmpose.models.critic import Critic
from rfmpose.models.networks import TorchNetworks
from rfmpose.models.scorer import candidate_frames
from rfmpose.models.velocity import VelocityNet
from rfmpose.registry import build

Spec = str | Mapping[str, Any]

#: Candidates scored at a time: the scorer's (candidates × points × width) activations of a few
#: objects stay in the CPU's cache, which made 32 objects of K = 50 score about twice as fast on
#: 2 cores (the result does not change).
SCORER_CHUNK = 200


class PoseModel(nn.Module):
    """Encoder, velocity field Γθ, optional size head and optional critic, with sampling.

    Args:
        encoder: Encoder spec (registry kind ``encoder``).
        pose: Pose parameterisation spec (kind ``pose``).
        velocity: Keyword arguments of :class:`~rfmpose.models.velocity.VelocityNet` (its
            sizes follow from the encoder and the parameterisation).
        size_head: Size-head spec (kind ``size_head``), or None for no size prediction.
        integrator: Integrator spec (kind ``integrator``) of :meth:`sample`. Stage 2 sets
            ``euler``: its MDP's transitions are Euler steps.
        critic: Keyword arguments of :class:`~rfmpose.models.critic.Critic` (``hidden_dim``,
            ``num_points``), or None for a model without one (stage 1).
        size_encoder: Give the size head a frozen copy of the encoder, so that fine-tuning the
            encoder (stage 2 with ``ppo.train_encoder``) leaves the sizes unchanged.
        cloud_filter: Cloud filter spec (kind ``cloud_filter``) run on the points before
            everything else, in training (:meth:`observe`) and in :meth:`estimate`.
        scorer: Candidate-scorer spec (kind ``scorer``, :mod:`rfmpose.models.scorer`), or None
            for a model without one; needs a size head (it reads the predicted box).
    """

    def __init__(self, encoder: Spec = "pointnet", pose: Spec = "rot6d", velocity: Mapping[str, Any] | None = None,
                 size_head: Spec | None = None, integrator: Spec = "euler", critic: Mapping[str, Any] | None = None,
                 size_encoder: bool = False, cloud_filter: Spec = "none", scorer: Spec | None = None) -> None:
        super().__init__()
        if scorer is not None and size_head is None:
            raise ValueError("a scorer reads the predicted box: it needs a model with a size head")
        self.spec: dict[str, Any] = to_plain(dict(
            encoder=encoder, pose=pose, velocity=dict(velocity or {}), size_head=size_head,
            integrator=integrator, critic=None if critic is None else dict(critic), size_encoder=bool(size_encoder),
            cloud_filter=cloud_filter))
        if scorer is not None:  # absent, not None, in the specs of models without one (older files)
            self.spec["scorer"] = to_plain(scorer)
        self.cloud_filter = build("cloud_filter", self.spec["cloud_filter"])
        self.pose = build("pose", self.spec["pose"])
        self.encoder = build("encoder", self.spec["encoder"])
        feature_dim = self.encoder.feature_dim
        self.velocity = VelocityNet(feature_dim=feature_dim, pose_dim=self.pose.dim, rot_dim=self.pose.rot_dim,
                                    **self.spec["velocity"])
        self.size = None if size_head is None else build("size_head", self.spec["size_head"], feature_dim=feature_dim)
        self.size_encoder = copy.deepcopy(self.encoder).requires_grad_(False) if size_encoder else None
        self.critic = None if critic is None else Critic(feature_dim, self.pose.dim, **self.spec["critic"])
        self.integrator = build("integrator", self.spec["integrator"])
        self.scorer = None if scorer is None else build("scorer", self.spec["scorer"])
        #: The confidence calibration (:class:`~rfmpose.inference.confidence.Calibrator`) a
        #: checkpoint brings (``rfmpose calibrate``), or None: estimates then have no confidence.
        self.confidence: Any = None

    def copy_networks(self, other: "PoseModel") -> None:
        """Load ``other``'s encoder, velocity field and size head (and, where this model has a
        frozen size encoder, ``other``'s encoder into it); the critic keeps its weights."""
        self.encoder.load_state_dict(other.encoder.state_dict())
        self.velocity.load_state_dict(other.velocity.state_dict())
        if self.size is not None:
            self.size.load_state_dict(other.size.state_dict())
        if self.size_encoder is not None:
            source = other.size_encoder if other.size_encoder is not None else other.encoder
            self.size_encoder.load_state_dict(source.state_dict())

    @property
    def device(self) -> torch.device:
        """Device of the weights."""
        return next(self.parameters()).device

    # -- the networks ---------------------------------------------------------------------------
    def observe(self, points: Tensor, cloud_filter: Any = None) -> tuple[Tensor, Tensor]:
        """Clouds ``(B, N, 3)`` through the cloud filter (``cloud_filter``, a spec or instance,
        else the model's own), and the fraction of points it kept ``(B,)``."""
        flt = self.cloud_filter if cloud_filter is None else build_component("cloud_filter", cloud_filter)
        return flt(points)

    def encode_pose(self, rotation: Tensor, translation: Tensor, points: Tensor) -> Tensor:
        """Pose vectors ``(B, [K,] D)`` of poses relative to the clouds' ``(B, N, 3)`` centroids."""
        centroid = points.mean(1)
        if rotation.dim() == 4:
            centroid = centroid[:, None]
        return self.pose.encode(rotation, translation, centroid)

    def predict_size(self, points: Tensor, feature: Tensor) -> Tensor | None:
        """Metric box sides ``(B, 3)`` of clouds with encoder features ``feature``, or None."""
        if self.size is None:
            return None
        return self.size(self.size_encoder(points) if self.size_encoder is not None else feature)

    def critic_context(self, feature: Tensor, points: Tensor, cond: Tensor | None = None) -> dict[str, Tensor]:
        """What the critic needs of a batch of objects: its condition ``cond`` (computed from
        ``feature`` unless given) and, when it reads points, the selected ``points``, the clouds'
        ``centroid`` and mean radius ``scale``."""
        ctx = {"cond": self.critic.condition(feature) if cond is None else cond}
        if self.critic.num_points:
            centroid = points.mean(1)
            ctx["points"] = self.critic.select_points(points)
            ctx["centroid"] = centroid
            ctx["scale"] = (points - centroid[:, None]).norm(dim=-1).mean(1).clamp_min(1e-6)
        return ctx

    def critic_values(self, x: Tensor, t: Tensor | float, ctx: Mapping[str, Tensor], obj: Tensor | None = None,
                      critic: Any = None) -> Tensor:
        """Values ``(..., 2)`` = ``[V_rot, V_trans]`` of states ``x`` at times ``t``: ``(B, K, D)``
        of the ``B`` objects of ``ctx`` (:meth:`critic_context`), or ``(M, D)`` with ``obj (M,)``
        their object indices; ``critic`` is the network's runner (default: :attr:`critic`)."""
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
        network = self.critic if critic is None else critic
        return network(flat, t, ctx["cond"][obj], local).view(*x.shape[:-1], 2)

    def candidate_scores(self, points: Tensor, rotations: Tensor, translations: Tensor, size: Tensor,
                         scorer: Any = None) -> Tensor:
        """The scorer's ``[s_rot, s_trans]`` ``(B, K, 2)`` of candidates ``(B, K, 3, 3)``, ``(B, K, 3)``
        of clouds ``(B, N, 3)`` with predicted sides ``size (B, 3)``; ``scorer`` is the network's
        runner (default: :attr:`scorer`)."""
        local, half = candidate_frames(points, rotations, translations, size, self.scorer.num_points)
        network = self.scorer if scorer is None else scorer
        local, half = local.flatten(0, 1), half.flatten(0, 1)
        chunks = [network(local[i:i + SCORER_CHUNK], half[i:i + SCORER_CHUNK])
                  for i in range(0, local.shape[0], SCORER_CHUNK)]
        return torch.cat(chunks).view(*rotations.shape[:2], 2)

    # -- sampling and estimation ----------------------------------------------------------------
    def prior(self, points: Tensor, num_candidates: int, generator: Any = None) -> Tensor:
        """Prior draws ``ε ~ N(0, I)`` ``(B, K, D)``, from one torch generator for the batch or
        one per object (then each object's draws depend on its own generator alone)."""
        b, k, d = points.shape[0], int(num_candidates), self.pose.dim
        if isinstance(generator, (list, tuple)):
            if len(generator) != b:
                raise ValueError(f"{len(generator)} generators for {b} objects; give one per object")
            draws = [torch.randn(k, d, generator=g, dtype=points.dtype, device=g.device) for g in generator]
            return torch.stack(draws).to(points.device)
        device = points.device if generator is None else generator.device
        return torch.randn(b, k, d, generator=generator, dtype=points.dtype, device=device).to(points.device)

    @torch.no_grad()
    def sample(self, points: Tensor, num_candidates: int, steps: int, x_init: Tensor | None = None,
               t0: float = 0.0, generator: torch.Generator | None = None, return_path: bool = False,
               score: bool = False, networks: Any = None, encoded: dict[str, Tensor] | None = None) -> dict[str, Tensor]:
        """K pose candidates per object, integrated from the prior (or from a given pose).

        Args:
            points: Clouds ``(B, N, 3)``.
            num_candidates: K.
            steps: Integration steps from ``t0`` to 1.
            x_init: Pose vectors ``(B, D)`` or ``(B, K, D)`` (see :meth:`encode_pose`) the flow
                starts from at ``t0``: ``x_t0 = t0·x_init + (1 − t0)·ε`` (tracking).
            t0: Start time (0 without ``x_init``).
            generator: Torch generator of the prior draws, or a list of one per object
                (:meth:`prior`).
            return_path: Also return the states at every grid time, ``"path" (steps + 1, B, K, D)``.
            score: Also return the learned scores of the candidates: the critic's values
                ``"v_rot"``, ``"v_trans"`` ``(B, K)`` at the state of the last step's start,
                ``s_{H−1}`` (with a critic), and the scorer's ``"s_rot"``, ``"s_trans"`` of the final
                candidates (with a scorer); needs one of the two.
            networks: The runner of the networks (:mod:`rfmpose.models.networks`; a backend of
                :mod:`rfmpose.inference.backends`); None: this model's modules in torch.
            encoded: The runner's ``encode(points)`` of these clouds, when already computed.

        Returns:
            ``{"R": (B, K, 3, 3), "t": (B, K, 3), "x": (B, K, D), "feature": (B, F)}``, + ``"size"
            (B, 3)`` with a size head, + ``"path"``, + values.
        """
        if x_init is None and t0 != 0.0:
            raise ValueError("t0 > 0 needs x_init, the pose the flow starts from")
        if not 0.0 <= t0 < 1.0:
            raise ValueError(f"t0 must be in [0, 1), got {t0}")
        if score and self.critic is None and self.scorer is None:
            raise ValueError("score=True needs a model with a critic (stage=ppo) or a scorer (stage=scorer)")
        nets = TorchNetworks(self) if networks is None else networks
        encoded = nets.encode(points) if encoded is None else encoded
        feature, cond = encoded["feature"], encoded["cond"]
        steps = int(steps)
        eps = self.prior(points, num_candidates, generator)
        if x_init is not None:
            x_init = x_init.to(points)
            eps = t0 * (x_init[:, None, :] if x_init.dim() == 2 else x_init) + (1.0 - t0) * eps
        path = self.integrator(lambda x, t: nets.velocity(x, t, cond), eps, t0=t0, t1=1.0, steps=steps,
                               return_path=return_path or score)
        x = path[-1] if return_path or score else path
        rotation, translation = self.pose.decode(x, points.mean(1)[:, None, :])
        out = {"R": rotation, "t": translation, "x": x, "feature": feature}
        if "size" in encoded:
            out["size"] = encoded["size"]
        if return_path:
            out["path"] = path
        if score and self.scorer is not None:
            scores = self.candidate_scores(points, rotation, translation, encoded["size"], scorer=nets.scorer)
            out["s_rot"], out["s_trans"] = scores[..., 0], scores[..., 1]
        if score and self.critic is not None:
            t_last = t0 + (steps - 1) * ((1.0 - t0) / steps)
            ctx = self.critic_context(feature, points, encoded["critic_cond"])
            values = self.critic_values(path[-2], t_last, ctx, critic=nets.critic)
            out["v_rot"], out["v_trans"] = values[..., 0], values[..., 1]
        return out

    @torch.no_grad()
    def estimate(self, batch: Mapping[str, Any], settings: Any = None, x_init: Tensor | None = None, t0: float = 0.0,
                 generator: Any = None, return_candidates: bool = False, networks: Any = None) -> dict[str, Tensor]:
        """Poses of a batch of object samples: K candidates, ranked, aggregated, then refined.

        Args:
            batch: Object samples; ``points (B, N, 3)`` is needed (the ``oracle`` ranker also
                reads ``R``, ``t``, ``category``, ``handle_visible``).
            settings: An :class:`~rfmpose.inference.settings.InferenceSettings` (or a mapping
                of some of its fields; None: the defaults): K, H (from ``t0``), the ranker and ρ,
                the aggregator, the cloud filter (None: the model's own) and the refinement
                passes, each a warm start of the flow from the current estimate with K new
                candidates. ``backend``, ``precision``, ``num_points`` and ``max_batch`` are the
                caller's (``networks``, the batch).
            x_init: Start poses of a warm-started flow (see :meth:`sample`).
            t0: Start time of a warm-started flow.
            generator: Torch generator of the prior draws, or one per object.
            return_candidates: Also return the last pass's ``candidates_R (B, K, 3, 3)``,
                ``candidates_t (B, K, 3)``, the ranker's 0/1 keep-weights ``candidates_keep_rot``,
                ``candidates_keep_trans (B, K)``, the scores it ranked by (``candidates_score_rot``,
                ``candidates_score_trans``, when it read any) and, with a critic,
                ``candidates_v_rot``, ``candidates_v_trans (B, K)``, with a scorer
                ``candidates_s_rot``, ``candidates_s_trans``.
            networks: The runner of the networks (see :meth:`sample`).

        Returns:
            ``{"R": (B, 3, 3), "t": (B, 3), "inlier_fraction": (B,)}`` (the fraction of points
            the cloud filter kept; + ``"size" (B, 3)`` with a size head; + ``"confidence" (B,)``,
            the estimated probability of a 5°5cm success, with a calibrated model and the
            batch's ``category``; + candidates, and with them ``confidence_features (B, 9)``,
            :func:`~rfmpose.inference.confidence.confidence_features`).
        """
        from rfmpose.inference.settings import InferenceSettings

        s = InferenceSettings.of(settings)
        points, inliers = self.observe(torch.as_tensor(batch["points"]).to(self.device), s.cloud_filter)
        batch = {**batch, "points": points}
        rank, agg = build_ranker(s.ranker), build_component("aggregator", s.aggregator)
        score = (self.critic is not None or self.scorer is not None) and (
            reads_learned_scores(rank, self) or return_candidates)
        nets = TorchNetworks(self) if networks is None else networks
        encoded = nets.encode(points)
        steps = s.steps
        for i in range(1 + s.refine.passes):
            if i > 0:
                x_init, t0, steps = self.encode_pose(rotation, translation, points), s.refine.start, s.refine.steps
            c = self.sample(points, s.num_candidates, steps, x_init=x_init, t0=t0, generator=generator, score=score,
                            networks=nets, encoded=encoded)
            ranked = rank_candidates(c["R"], c["t"], rank, s.keep_ratio, *learned_scores(rank, c), batch,
                                     size=c.get("size"))
            rotation, translation = agg(c["R"], c["t"], *ranked[2:])
        out = {"R": rotation, "t": translation, "inlier_fraction": inliers}
        if "size" in c:
            out["size"] = c["size"]
        if "category" in batch and (self.confidence is not None or return_candidates):
            out.update(self._confidence_out(c, ranked[2], out, batch["category"], points, return_candidates))
        if return_candidates:
            out.update(self._candidates_out(c, ranked))
        return out

    def _confidence_out(self, c: Mapping[str, Any], keep: Tensor, out: Mapping[str, Tensor], category: Any,
                        points: Tensor, features_too: bool) -> dict[str, Tensor]:
        """``confidence`` (a calibrated model) and, if ``features_too``, ``confidence_features``
        of estimates ``out`` from one pass's candidates ``c`` and the ranker's keep-weights."""
        category = torch.as_tensor(category).reshape(-1).cpu()
        features = confidence_features(c["R"], c["t"], keep, out["R"], out["t"], category, out["inlier_fraction"],
                                       points, c.get("size"))
        device = out["R"].device
        result = {"confidence_features": features.to(device)} if features_too else {}
        if self.confidence is not None:
            result["confidence"] = self.confidence(features, category).to(device)
        return result

    @staticmethod
    def _candidates_out(c: Mapping[str, Any], ranked: tuple) -> dict[str, Tensor]:
        """The ``candidates_*`` entries of :meth:`estimate` from one pass's candidates and
        :func:`~rfmpose.inference.pipeline.rank_candidates` output."""
        rot_s, trans_s, rot_w, trans_w = ranked
        out = {f"candidates_{key}": c[key] for key in ("R", "t", "v_rot", "v_trans", "s_rot", "s_trans") if key in c}
        out.update(candidates_keep_rot=rot_w, candidates_keep_trans=trans_w)
        if rot_s is not None and trans_s is not None:
            out.update(candidates_score_rot=rot_s, candidates_score_trans=trans_s)
        return out
