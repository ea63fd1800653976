"""Where the candidates are, before and after stage 2: the mechanism table of the positive control.

    python experiments/probes/basin_bias.py --model Flow=A.ckpt --model RL=P.ckpt [--seed 0] [--out table.md]

For each model, K = 50 candidates per test object of the default synthetic world (H = 20; the
policy mean for a stage-2 model, its clouds through its cloud filter), the same prior draws for
every model. Per model it reports:

* the shares of all candidates within 5°, 5–30° and 30° or more of the truth (symmetry-aware);
* the spread of the right-basin candidates (those within 30°): the median angle to their own mean;
* the right-basin mean: the chordal mean of an object's right-basin candidates, and the share of
  objects where that mean is itself more than 5° off (a bias of the basin as a whole);
* the mean of all candidates (Flow + mean / RL + mean) at 5° and its failures split into those
  whose right-basin mean is already off (bias) and those pulled off by wrong-basin candidates.

``experiments/findings/ppo.md`` ("Positive control") reports what it found.
"""

from __future__ import annotations

import argparse
import sys


def _table(args) -> str:
    import torch

    from rfmpose.cli import compose_config
    from rfmpose.inference.checkpoints import load_pose_model
    from rfmpose.metrics.errors import rotation_error_deg
    from rfmpose.registry import build

    torch.set_num_threads(args.threads)
    cfg = compose_config("eval", [f"data.root={args.root}"])
    dm = build("datamodule", cfg.data)
    dm.prepare_data()
    batches = list(dm.test_dataloader())
    mean = build("aggregator", "mean")
    rows = []
    for spec in args.model:
        name, path = spec.split("=", 1)
        model, _ = load_pose_model(path)
        stats = {"near": [], "mid": [], "far": [], "spread": [], "biased": [], "mean_ok": [], "fail_bias": [],
                 "fail_pull": []}
        for i, b in enumerate(batches):
            points = model.observe(b["points"])[0]
            c = model.sample(points, 50, 20, generator=torch.Generator().manual_seed(args.seed + i))
            k = c["R"].shape[1]
            handle = torch.as_tensor(b.get("handle_visible", torch.ones(len(points), dtype=torch.bool)))
            cat = torch.as_tensor(b["category"])
            err = rotation_error_deg(c["R"], b["R"][:, None].expand_as(c["R"]), cat[:, None].expand(-1, k),
                                     handle[:, None].expand(-1, k))
            right = (err < 30).float()
            has = right.sum(1) > 0
            R_right, _ = mean(c["R"], c["t"], right.clamp_min(1e-6), right.clamp_min(1e-6))
            e_right = rotation_error_deg(R_right, b["R"], cat, handle)
            R_all, _ = mean(c["R"], c["t"], torch.ones_like(right), torch.ones_like(right))
            e_all = rotation_error_deg(R_all, b["R"], cat, handle)
            to_own = rotation_error_deg(c["R"], R_right[:, None].expand_as(c["R"]), cat[:, None].expand(-1, k),
                                        handle[:, None].expand(-1, k))
            stats["near"].append((err < 5).float().flatten())
            stats["mid"].append(((err >= 5) & (err < 30)).float().flatten())
            stats["far"].append((err >= 30).float().flatten())
            stats["spread"].append(to_own[right.bool()])
            stats["biased"].append((e_right[has] > 5).float())
            ok = e_all < 5
            stats["mean_ok"].append(ok.float())
            stats["fail_bias"].append((~ok & (~has | (e_right > 5))).float())
            stats["fail_pull"].append((~ok & has & (e_right <= 5)).float())
        v = {key: torch.cat(val) for key, val in stats.items()}
        rows.append(f"| {name} | {100 * v['near'].mean():.1f} | {100 * v['mid'].mean():.1f} | {100 * v['far'].mean():.1f} | "
                    f"{float(v['spread'].median()):.2f} | {100 * v['biased'].mean():.1f} | {100 * v['mean_ok'].mean():.1f} | "
                    f"{100 * v['fail_bias'].mean():.1f} | {100 * v['fail_pull'].mean():.1f} |")
    return ("| model | candidates < 5° (%) | 5–30° | ≥ 30° | right-basin spread, median (°) | right-basin mean > 5° off "
            "(% of objects) | mean of all within 5° (%) | its failures: basin biased (%) | pulled by other basins (%) |\n"
            "|:--|--:|--:|--:|--:|--:|--:|--:|--:|\n" + "\n".join(rows))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", required=True, metavar="NAME=CKPT")
    ap.add_argument("--root", default="data_cache/synth/default")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="also append the table to this Markdown file")
    args = ap.parse_args(argv)
    table = _table(args)
    print(table)
    if args.out:
        with open(args.out, "a", encoding="utf-8") as fh:
            fh.write(f"seed {args.seed}: {' '.join(args.model)}\n\n{table}\n\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
