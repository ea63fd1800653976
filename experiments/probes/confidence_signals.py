"""Which per-estimate signals say how sure an estimate is: the critic's and the scorer's values,
the candidates' dispersion, the inlier fraction.

    python experiments/probes/confidence_signals.py --ckpt bundled --ckpt P.ckpt [--root WORLD] [--seed 0]

For each model, ``rfmpose eval``'s pipeline (its defaults; the learned scores of ``auto``: the
scorer's, else the critic's) on the test split of ``--root``, and per estimate:

* ``learned score``: the mean of the rotation scores of the candidates the ranker kept;
* ``agreement``: the share of the kept candidates within 10° of the estimate;
* ``spread``: minus the median angle of the kept candidates to the estimate;
* ``inlier fraction``: the share of the points the cloud filter kept.

Reported: the rank correlation (Spearman) of each signal with minus the rotation error, and its
AUROC for telling estimates within 5° and 5 cm from the others (0.5: no information).
``experiments/findings/ppo.md`` ("The critic as a confidence estimator") reports what it found.
"""

from __future__ import annotations

import argparse
import sys


def _auroc(score, positive) -> float:
    """Probability that a random positive scores above a random negative (ties count half)."""
    import numpy as np
    from scipy.stats import rankdata

    positive = np.asarray(positive, bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(score)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def _signals(ckpt: str, root: str, seed: int):
    import numpy as np
    import torch

    from rfmpose.cli import compose_config
    from rfmpose.inference.loading import load_estimator
    from rfmpose.metrics.errors import pose_errors, rotation_error_deg
    from rfmpose.registry import build

    cfg = compose_config("eval", [f"data.root={root}", f"seed={seed}"])
    estimator = load_estimator(ckpt, cfg=cfg)
    dm = build("datamodule", cfg.data)
    dm.prepare_data()
    rows = {"learned score": [], "agreement": [], "spread": [], "inlier fraction": [], "rot_err": [], "ok": []}
    for b in dm.test_dataloader():
        out = estimator.estimate_samples(b, return_candidates=True)
        k = out["candidates_R"].shape[1]
        handle = torch.as_tensor(b.get("handle_visible", torch.ones(len(b["points"]), dtype=torch.bool)))
        cat = torch.as_tensor(b["category"])
        rot_err, trans_err = pose_errors(out["R"], out["t"], b["R"], b["t"], cat, handle)
        keep = out["candidates_keep_rot"] > 0.5
        to_est = rotation_error_deg(out["candidates_R"], out["R"][:, None].expand_as(out["candidates_R"]),
                                    cat[:, None].expand(-1, k), handle[:, None].expand(-1, k))
        score = out.get("candidates_score_rot")
        for i in range(len(keep)):
            kept = to_est[i][keep[i]]
            rows["learned score"].append(float(score[i][keep[i]].mean()) if score is not None else float("nan"))
            rows["agreement"].append(float((kept < 10).float().mean()))
            rows["spread"].append(-float(kept.median()))
            rows["inlier fraction"].append(float(out["inlier_fraction"][i]))
        rows["rot_err"] += rot_err.tolist()
        rows["ok"] += ((rot_err < 5) & (trans_err < 5)).tolist()
    return {key: np.asarray(value, float) for key, value in rows.items()}, getattr(estimator, "name", ckpt)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", action="append", required=True, help="a checkpoint or model name (repeatable)")
    ap.add_argument("--root", default="data_cache/synth/default")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import numpy as np
    import torch
    from scipy.stats import spearmanr

    torch.set_num_threads(args.threads)
    print("| model | signal | Spearman with −rotation error | AUROC of 5°5cm success |\n|:--|:--|--:|--:|")
    for ckpt in args.ckpt:
        rows, name = _signals(ckpt, args.root, args.seed)
        for signal in ("learned score", "agreement", "spread", "inlier fraction"):
            x = rows[signal]
            if np.isnan(x).all():
                continue
            rho = spearmanr(x, -rows["rot_err"]).statistic
            print(f"| {name} | {signal} | {rho:.2f} | {_auroc(x, rows['ok'] > 0.5):.2f} |")
        print(f"| {name} | (estimates within 5°5cm) | {100 * rows['ok'].mean():.1f} % of {len(x)} | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
