"""Per-estimate confidence: the estimated probability that a pose is within 5° and 5 cm of the truth.

Every model's estimate comes with its candidates, and how they lie around the estimate says how
sure it is (``experiments/findings/ppo.md``, "The critic as a confidence estimator": the kept
candidates' spread rates estimates as well as a critic does). :func:`confidence_features` turns
the last pass's candidates, and the cloud against the estimate's box, into nine numbers (:data:`FEATURES`); a :class:`Calibrator`, a
logistic model of them with a term and a spread slope per category, fitted by ``rfmpose
calibrate`` on a world of shapes other than the test split's and stored in the checkpoint,
maps them to a probability. :func:`calibration_metrics` says how well it does (expected
calibration error, AUROC, the accuracy-coverage curve; docs/evaluation.md, "Confidence").
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rfmpose.categories import CATEGORIES
from rfmpose.errors import UserError

#: The features of one estimate, in the order of :func:`confidence_features`' columns.
FEATURES: tuple[str, ...] = (
    "rotation_spread",     # log(1 + median angle, degrees, of the kept candidates to the estimate)
    "axis_spread",         # the same for the angle of the y-axes only (what a symmetric pose keeps)
    "translation_spread",  # log(0.05 + median distance, cm, of the kept candidates to the estimate)
    "mode_mass",           # share of all K candidates within 10° and 2 cm of the estimate
    "success_mass",        # share of all K candidates within 5° and 5 cm of the estimate
    "tail_angle",          # log(1 + 90th percentile of all K candidates' angles to the estimate)
    "inlier_fraction",     # share of the points the cloud filter kept
    "box_outside",         # log(0.05 + mean distance, cm, of the points outside the estimate's box, 20 % wider)
    "box_outside_share",   # share of the points outside that box
)

#: The widening of the estimate's box in the box features (the ``box_fit`` ranker's default).
BOX_MARGIN = 0.2

#: The success a confidence estimates: rotation and translation errors at most these (°, cm).
SUCCESS_DEG, SUCCESS_CM = 5.0, 5.0


def confidence_features(candidates_R: Tensor, candidates_t: Tensor, keep: Tensor, R: Tensor, t: Tensor,
                        category: Tensor, inlier_fraction: Tensor, points: Tensor | None = None,
                        size: Tensor | None = None) -> Tensor:
    """The :data:`FEATURES` of estimates ``R (B, 3, 3)``, ``t (B, 3)`` from their candidates.

    Args:
        candidates_R: The last pass's candidate rotations ``(B, K, 3, 3)``.
        candidates_t: Their translations ``(B, K, 3)`` (metres).
        keep: The ranker's rotation keep-weights ``(B, K)`` (0/1).
        R: The estimates' rotations.
        t: Their translations.
        category: Category indices ``(B,)``: the rotation angles of bottles, bowls and cans
            are those of their symmetry axis.
        inlier_fraction: ``(B,)``.
        points: The filtered clouds ``(B, N, 3)`` the estimate was made from.
        size: The estimated box sides ``(B, 3)``; without it (or ``points``) the box features
            are those of a perfect fit (0 outside).

    Returns:
        ``(B, 9)`` float32 features.
    """
    from rfmpose.inference.rankers import box_outside_distances
    from rfmpose.metrics.errors import rotation_error_deg

    b, k = candidates_R.shape[:2]
    cat = category.reshape(b, 1).expand(b, k).cpu()
    est_R = R[:, None].expand_as(candidates_R)
    full = rotation_error_deg(candidates_R.detach(), est_R.detach(), cat, True).float()
    up_dot = (candidates_R[..., :, 1] * est_R[..., :, 1]).sum(dim=-1).detach().float().cpu()
    axis = torch.rad2deg(torch.acos(up_dot.clamp(-1.0, 1.0))).to(full.device)  # the y-axes' angle, any category
    dist = ((candidates_t - t[:, None]).norm(dim=-1) * 100.0).detach().float().to(full.device)
    kept = (keep > 0.5).to(full.device)
    kept = torch.where(kept.any(dim=1, keepdim=True), kept, torch.ones_like(kept))  # no kept: all count

    def kept_median(x: Tensor) -> Tensor:
        return torch.stack([row[mask].median() for row, mask in zip(x, kept)])

    columns = [
        torch.log1p(kept_median(full)),
        torch.log1p(kept_median(axis)),
        torch.log(0.05 + kept_median(dist)),
        ((full <= 10.0) & (dist <= 2.0)).float().mean(dim=1),
        ((full <= SUCCESS_DEG) & (dist <= SUCCESS_CM)).float().mean(dim=1),
        torch.log1p(torch.quantile(full, 0.9, dim=1)),
        inlier_fraction.detach().float().reshape(b).to(full.device),
    ]
    if points is not None and size is not None:
        outside = box_outside_distances(R[:, None].detach(), t[:, None].detach(), points.detach().to(R),
                                        size.detach().to(R), BOX_MARGIN)[:, 0].float().cpu()
        columns += [torch.log(0.05 + 100.0 * outside.mean(dim=1)), (outside > 0).float().mean(dim=1)]
    else:
        columns += [torch.full((b,), math.log(0.05)), torch.zeros(b)]
    return torch.stack(columns, dim=1).cpu()


def _design(features: Tensor, category: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Standardised features, a one-hot category and the category × rotation-spread slopes."""
    z = (features.double() - mean) / std
    onehot = torch.nn.functional.one_hot(category.long().cpu(), len(CATEGORIES)).double()
    return torch.cat([z, onehot, onehot * z[:, :1]], dim=1)


@dataclass(frozen=True)
class Calibrator:
    """A fitted map from :data:`FEATURES` to the probability of a 5°5cm success.

    Attributes:
        mean: Per-feature mean of the calibration set (standardisation).
        std: Per-feature standard deviation.
        weights: Logistic weights: one per feature, one per category, one spread slope per category.
        bias: Logistic intercept.
        fitted_on: What it was fitted on (data root, split, objects, its own metrics there).
    """

    mean: tuple[float, ...]
    std: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float
    fitted_on: Mapping[str, Any] = field(default_factory=dict)

    def __call__(self, features: Tensor, category: Tensor) -> Tensor:
        """The confidences ``(B,)`` (float32) of features ``(B, 9)`` and categories ``(B,)``."""
        x = _design(features, category, torch.tensor(self.mean, dtype=torch.float64),
                    torch.tensor(self.std, dtype=torch.float64))
        return torch.sigmoid(x @ torch.tensor(self.weights, dtype=torch.float64) + self.bias).float()

    @classmethod
    def fit(cls, features: Tensor, category: Tensor, success: Tensor, l2: float = 1e-2,
            fitted_on: Mapping[str, Any] | None = None) -> "Calibrator":
        """Maximum-likelihood logistic weights with an L2 penalty ``l2 · ‖w‖²`` (the intercept free).

        Raises:
            UserError: Fewer than 20 estimates, or all of them successes or all failures.
        """
        from scipy.optimize import minimize

        y = success.double().cpu().numpy()
        if len(y) < 20 or y.min() == y.max():
            raise UserError(f"calibration needs at least 20 estimates with both successes and failures at "
                            f"{SUCCESS_DEG:g}°{SUCCESS_CM:g}cm; got {len(y)} estimates, {int(y.sum())} successes")
        f = features.double().cpu()
        mean, std = f.mean(dim=0), f.std(dim=0).clamp_min(1e-6)
        x = _design(f, category, mean, std).numpy()
        n = len(y)

        def loss(params: np.ndarray) -> tuple[float, np.ndarray]:
            w, c = params[:-1], params[-1]
            logits = x @ w + c
            p = 1.0 / (1.0 + np.exp(-logits))
            nll = np.logaddexp(0.0, logits) - y * logits
            grad = np.concatenate([x.T @ (p - y) / n + 2 * l2 * w, [np.mean(p - y)]])
            return float(nll.mean() + l2 * (w @ w)), grad

        result = minimize(loss, np.zeros(x.shape[1] + 1), jac=True, method="L-BFGS-B")
        return cls(mean=tuple(mean.tolist()), std=tuple(std.tolist()), weights=tuple(result.x[:-1].tolist()),
                   bias=float(result.x[-1]), fitted_on=dict(fitted_on or {}))

    def as_dict(self) -> dict[str, Any]:
        """Plain data, as a checkpoint stores it (``ckpt["rfmpose"]["confidence"]``)."""
        return {"features": list(FEATURES), "categories": list(CATEGORIES), "mean": list(self.mean),
                "std": list(self.std), "weights": list(self.weights), "bias": self.bias,
                "fitted_on": dict(self.fitted_on)}

    @classmethod
    def from_dict(cls, data: Any, source: str = "checkpoint") -> "Calibrator":
        """A calibrator from :meth:`as_dict`'s data.

        Raises:
            UserError: Data of another feature set or category list, or not numbers of the right count.
        """
        if not isinstance(data, Mapping):
            raise UserError(f"{source}: its confidence calibration is not a mapping ({type(data).__name__})")
        if list(data.get("features", ())) != list(FEATURES) or list(data.get("categories", ())) != list(CATEGORIES):
            raise UserError(f"{source}: its confidence calibration is of other features or categories; "
                            f"expected features {list(FEATURES)}; refit it with `rfmpose calibrate`")
        nf, nw = len(FEATURES), len(FEATURES) + 2 * len(CATEGORIES)
        try:
            mean, std = tuple(map(float, data["mean"])), tuple(map(float, data["std"]))
            weights, bias = tuple(map(float, data["weights"])), float(data["bias"])
        except (KeyError, TypeError, ValueError) as exc:
            raise UserError(f"{source}: its confidence calibration is incomplete or not numbers ({exc})") from None
        if len(mean) != nf or len(std) != nf or len(weights) != nw or not all(
                math.isfinite(v) for v in (*mean, *std, *weights, bias)) or min(std) <= 0:
            raise UserError(f"{source}: its confidence calibration has {len(mean)} means, {len(std)} deviations and "
                            f"{len(weights)} weights (expected {nf}, {nf} positive, {nw}, all finite)")
        fitted_on = data.get("fitted_on", {})
        return cls(mean, std, weights, bias, dict(fitted_on) if isinstance(fitted_on, Mapping) else {})


def success_of(rot_err_deg: Any, trans_err_cm: Any) -> np.ndarray:
    """Whether each estimate is within :data:`SUCCESS_DEG` and :data:`SUCCESS_CM` (≤, as NOCS counts)."""
    return (np.asarray(rot_err_deg, float) <= SUCCESS_DEG) & (np.asarray(trans_err_cm, float) <= SUCCESS_CM)


def auroc(score: Sequence[float], positive: Sequence[bool]) -> float:
    """Probability that a random success scores above a random failure (ties count half; NaN
    without both)."""
    from scipy.stats import rankdata

    positive = np.asarray(positive, bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(np.asarray(score, float))
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def calibration_metrics(confidence: Sequence[float], success: Sequence[bool], bins: int = 10) -> dict[str, Any]:
    """How well confidences predict successes.

    Returns:
        ``ece`` (expected calibration error over ``bins`` equal-width bins), ``auroc``,
        ``brier``, ``mean_confidence``, ``success_rate``, ``reliability`` (per bin: its range,
        count, mean confidence and success rate) and ``coverage`` (the success rate of the
        ``c`` most confident share of the estimates, for ``c`` = 0.1, 0.2, ..., 1).
    """
    p = np.asarray(confidence, float)
    y = np.asarray(success, bool).astype(float)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    reliability, ece = [], 0.0
    for i in range(bins):
        sel = which == i
        if sel.any():
            ece += sel.mean() * abs(p[sel].mean() - y[sel].mean())
            reliability.append({"range": [float(edges[i]), float(edges[i + 1])], "count": int(sel.sum()),
                                "confidence": float(p[sel].mean()), "success_rate": float(y[sel].mean())})
    order = np.argsort(-p, kind="stable")
    coverage = []
    for c in np.linspace(0.1, 1.0, 10):
        top = order[:max(1, int(round(c * len(p))))]
        coverage.append({"coverage": round(float(c), 2), "success_rate": float(y[top].mean())})
    return {"ece": float(ece), "auroc": auroc(p, y > 0.5), "brier": float(np.mean((p - y) ** 2)),
            "mean_confidence": float(p.mean()), "success_rate": float(y.mean()), "count": int(len(p)),
            "reliability": reliability, "coverage": coverage}


def reliability_figure(metrics: Mapping[str, Any], title: str = "") -> bytes:
    """PNG bytes of :func:`calibration_metrics`' reliability diagram (success rate against
    confidence, per bin) beside its accuracy-coverage curve."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 4))
    bins = metrics["reliability"]
    left.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    left.bar([sum(b["range"]) / 2 for b in bins], [b["success_rate"] for b in bins], width=0.09,
             color="tab:blue", alpha=0.7, label="success rate")
    left.plot([b["confidence"] for b in bins], [b["success_rate"] for b in bins], "o-", color="tab:blue", ms=4)
    left.set(xlim=(0, 1), ylim=(0, 1), xlabel="confidence", ylabel="share within 5°5cm",
             title=f"reliability (ECE {metrics['ece']:.3f}, AUROC {metrics['auroc']:.2f})")
    left.legend(loc="upper left", fontsize=8)
    cov = metrics["coverage"]
    right.plot([c["coverage"] for c in cov], [c["success_rate"] for c in cov], "o-", color="tab:green", ms=4)
    right.axhline(metrics["success_rate"], color="0.6", lw=1, ls="--", label="all estimates")
    right.set(xlim=(0, 1.02), ylim=(0, 1.02), xlabel="share kept (most confident first)",
              ylabel="share within 5°5cm", title="accuracy against coverage")
    right.legend(loc="lower left", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return buffer.getvalue()
