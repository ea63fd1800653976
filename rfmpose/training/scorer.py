"""The scorer recipe: fit a candidate scorer to a frozen model's own candidates (``rfmpose fit stage=scorer``).

One training step, read top to bottom: the frozen flow draws ``train_candidates`` candidates for
each object of the batch (no gradients); their true errors are computed; the scorer
(:mod:`rfmpose.models.scorer`) scores them from the cloud in each candidate's frame; the loss is
the listwise cross-entropy of :func:`~rfmpose.models.scorer.listwise_loss`, for rotations
(``s_rot`` against the rotation errors) and translations (``s_trans`` against the translation
errors). Only the scorer learns; the flow, its encoder, size head and any critic stay as the
``init_from`` checkpoint has them, so the candidates at inference are the ones it was fitted to.
Validation runs the defaults (``ranker=auto``, which ranks by the scorer), as inference does.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from rfmpose.config import to_plain
from rfmpose.errors import UserError
from rfmpose.inference.pipeline import candidate_errors, rank_and_aggregate
from rfmpose.inference.refinement import Refinement
from rfmpose.inference.settings import from_config
from rfmpose.models.pose_model import PoseModel
from rfmpose.models.scorer import listwise_loss
from rfmpose.registry import register
from rfmpose.training.recipe import Recipe, lr_factor
from rfmpose.training.settings import ScorerSettings, as_dict, settings


@register("recipe", "scorer")
class ScorerModule(Recipe):
    """Supervised fitting of a model's candidate scorer, the rest of the model frozen (``stage=scorer``).

    Build it with :meth:`from_checkpoint` (or :meth:`from_config`).

    Args:
        model: The :attr:`PoseModel.spec` of the frozen model (any stage); the scorer's spec is
            added from ``scorer.network``.
        scorer: :class:`~rfmpose.training.settings.ScorerSettings` or a mapping of them.
        validation: :class:`~rfmpose.inference.settings.InferenceSettings` of validation, or a mapping.
        num_points: Points per cloud of the training data (stored for the Python API).
    """

    stage = "scorer"

    def __init__(self, model: Mapping[str, Any], scorer: Any = None, validation: Any = None,
                 num_points: int | None = None) -> None:
        super().__init__()
        s = settings(ScorerSettings, scorer, "scorer")
        val = self.setup_validation(validation)
        self.net = PoseModel(**{**to_plain(model), "scorer": s.network})
        self.net.requires_grad_(False)
        self.net.scorer.requires_grad_(True)
        self.save_hyperparameters({"model": self.net.spec, "scorer": as_dict(s), "validation": val.as_dict(),
                                   "num_points": num_points})
        self.settings = s

    @classmethod
    def from_checkpoint(cls, path: str, validation: Any = None, cloud_filter: Any = None,
                        **scorer: Any) -> "ScorerModule":
        """A module around the model of checkpoint ``path`` (stage fm, ppo or scorer; a scorer it
        has is replaced), with ``cloud_filter`` (a spec; None: the checkpoint's own).

        Raises:
            UserError: The file is not a readable rfmpose checkpoint, or its model has no size
                head (the scorer reads the predicted box).
        """
        from rfmpose.inference.checkpoints import load_pose_model

        source, meta = load_pose_model(path, option="init_from")
        if source.size is None:
            raise UserError(f"init_from={path}: its model has no size head, which the scorer reads; "
                            "train the flow with model.size_head=mlp (the stage=fm default)")
        spec = {key: value for key, value in source.spec.items() if key != "scorer"}
        if cloud_filter is not None:
            spec["cloud_filter"] = cloud_filter
        module = cls(spec, scorer=scorer, validation=validation, num_points=meta.get("num_points"))
        state = {key: value for key, value in source.state_dict().items() if not key.startswith("scorer.")}
        missing, unexpected = module.net.load_state_dict(state, strict=False)
        assert not unexpected and all(key.startswith("scorer.") for key in missing), (missing, unexpected)
        return module

    @classmethod
    def from_config(cls, cfg: Any) -> "ScorerModule":
        """The module of a composed config with ``stage=scorer`` and ``init_from`` set."""
        c = to_plain(cfg)
        if not c.get("init_from"):
            raise UserError("stage=scorer needs init_from=PATH, the checkpoint whose candidates it learns to rank "
                            "(e.g. RUN/checkpoints/last.ckpt)")
        return cls.from_checkpoint(str(c["init_from"]), validation=from_config(c), cloud_filter=c.get("cloud_filter"),
                                   **(c.get("scorer") or {}))

    def train(self, mode: bool = True) -> "ScorerModule":
        """Train mode for the scorer only: the frozen model keeps its inference behaviour."""
        super().train(mode)
        self.net.eval()
        self.net.scorer.train(mode)
        return self

    def configure_optimizers(self):
        """AdamW on the scorer, linear warm-up then cosine decay to 0 at the last step."""
        s = self.settings
        opt = torch.optim.AdamW(self.net.scorer.parameters(), lr=float(s.lr), weight_decay=float(s.weight_decay))
        total = max(int(self.trainer.estimated_stepping_batches), 1) if self._trainer is not None else 1
        schedule = {"warmup_steps": int(s.warmup_steps), "schedule": "cosine", "total_steps": total}
        factor = lambda step: lr_factor(step, **schedule)  # noqa: E731
        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def scorer_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The loss of one batch of objects and its statistics (also usable without a Trainer):
        the true errors of the top-scored candidate and of the average candidate (``refined_*``:
        of the refinement passes' candidates, with ``scorer.fit_refinement``)."""
        s = self.settings
        points = self.net.observe(torch.as_tensor(batch["points"]).to(self.net.device))[0]
        refine = Refinement.of(self.validation.refine if s.fit_refinement else None)
        k, x_init, t0, steps = int(s.train_candidates), None, 0.0, int(s.steps or self.validation.steps)
        loss, stats = 0.0, {}
        for i in range(1 + refine.passes):
            with torch.no_grad():
                if i > 0:
                    x_init, t0, steps = self._estimate_from(c, scores.detach(), batch, points), refine.start, refine.steps
                c = self.net.sample(points, k, steps, x_init=x_init, t0=t0)
                rot_err, trans_err = candidate_errors(c["R"], c["t"], batch)
            scores = self.net.candidate_scores(points, c["R"], c["t"], c["size"])
            loss = loss + (listwise_loss(scores[..., 0], rot_err, s.tau_rot_deg)
                           + listwise_loss(scores[..., 1], trans_err, s.tau_trans_cm))
            with torch.no_grad():
                top = scores.detach().argmax(1, keepdim=True)
                prefix = "" if i == 0 else "refined_"
                stats.update({f"{prefix}top_rot_err_deg": rot_err.gather(1, top[..., 0]).mean(),
                              f"{prefix}mean_rot_err_deg": rot_err.mean(),
                              f"{prefix}top_trans_err_cm": trans_err.gather(1, top[..., 1]).mean(),
                              f"{prefix}mean_trans_err_cm": trans_err.mean()})
        return loss, stats

    def _estimate_from(self, candidates: Mapping[str, torch.Tensor], scores: torch.Tensor,
                       batch: Mapping[str, Any], points: torch.Tensor) -> torch.Tensor:
        """The pose vectors of the estimates that the validation ranker and aggregator make of
        ``candidates`` scored ``scores (B, K, 2)``: where a refinement pass starts."""
        c = candidates
        rotation, translation = rank_and_aggregate(c["R"], c["t"], self.val_ranker, self.val_aggregator,
                                                   float(self.validation.keep_ratio), scores[..., 0], scores[..., 1],
                                                   {**batch, "points": points}, size=c["size"])
        return self.net.encode_pose(rotation, translation, points)

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        """One step of the listwise loss; logs it with the top and mean candidate errors."""
        loss, stats = self.scorer_loss(batch)
        b = batch["points"].shape[0]
        self.log("train/loss", loss, batch_size=b, prog_bar=True)
        for key, value in stats.items():
            self.log(f"train/{key}", value, batch_size=b, prog_bar=key == "top_rot_err_deg")
        return loss
