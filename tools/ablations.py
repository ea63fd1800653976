"""Reproduce the paper's ablations (Flow vs RL, ranking, K × ρ, H) on a test split.

Candidates are sampled once per model and step count H (K = 50 per object, the policy mean for
the PPO model); every ranking and aggregation variant is then applied to the same candidates,
so the tables differ only in what they vary. "Flow + value" scores the stage-1 candidates with
the stage-2 critic: with ``ppo.train_encoder=false`` (the default) both stages share the
encoder, so the critic sees exactly the features it was trained on.

    python tools/ablations.py --fm RUN_FM/checkpoints/last.ckpt --ppo RUN_PPO/checkpoints/last.ckpt \
        --output docs/results_ablations.md [data overrides, e.g. data=synth]
    python tools/ablations.py --fm RUN_FM/checkpoints/last.ckpt --seeds 0,1,2   # stage 1 only
    python tools/ablations.py --fm RUN_SCORER/checkpoints/last.ckpt --seeds 0,1,2 --ratios 0.1,0.2,0.3,0.6

Two pipelines, said in every table's title: table 0 is the pipeline users get (``rfmpose eval``'s
defaults: ρ = 0.3, ``mode``, one refinement pass) for each model and ranker over ``--seeds``;
tables 1 to 5 (with ``--ppo``) are the paper's (ρ = 0.6, Markley mean, no refinement pass).
Without ``--ppo``: table 0, stage 1's ranking × aggregation (mean, Markley, mode of the kept
candidates) over ``--seeds``, and the keep ratio ρ of each ranker the model allows
(``box_fit``, the scorer of a ``stage=scorer`` model, the oracle as the ceiling) with ``mode``,
on the same candidates. The clouds go through the model's cloud filter first, as in
``rfmpose eval``.

Prints the tables (Markdown) and writes them to ``--output`` with the command and the machine.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from rfmpose.cli import compose_config
from rfmpose.fileio import write_text
from rfmpose.inference.checkpoints import load_pose_model
from rfmpose.inference.pipeline import learned_scores, rank_and_aggregate
from rfmpose.metrics.errors import rotation_error_deg
from rfmpose.metrics.pose_accuracy import PoseAccuracy
from rfmpose.metrics.report import format_table
from rfmpose.registry import build

K_MAX = 50


@torch.no_grad()
def sample(model, batch, steps: int, critic, seed: int):
    """K_MAX candidates of ``model`` for ``batch``, the values at s_{H−1} of ``critic`` (the
    stage-2 model) and the predicted sizes (None without a size head)."""
    g = torch.Generator().manual_seed(seed)
    points = batch["points"]
    if model.critic is not None:
        out = model.sample(points, K_MAX, steps, generator=g, score=True)
        return out["R"], out["t"], out["v_rot"], out["v_trans"], out.get("size")
    cands = model.sample(points, K_MAX, steps, generator=g, return_path=True)
    ctx = critic.critic_context(critic.encoder(points), points)
    values = critic.critic_values(cands["path"][-2], (steps - 1) * (1.0 / steps), ctx)
    return cands["R"], cands["t"], values[..., 0], values[..., 1], cands.get("size")


def pipeline_table(models, batches, seeds) -> str:
    """Rows of the pipeline users get (``rfmpose eval``'s defaults: K = 50, H = 20, ρ = 0.3,
    ``mode``, one refinement pass) for each model and ranker, over the evaluation seeds:
    5°2cm and 10°5cm, mean ± half the range. The batches' clouds are filtered already."""
    from rfmpose.inference.settings import InferenceSettings

    lines = []
    for model_name, model in models.items():
        rankers = [("mean of all candidates", "none", "mean"), ("`auto` (the default)", "auto", "mode"),
                   *([("`value`", "value", "mode")] if model.critic is not None else []),
                   *([("`box_fit`", "box_fit", "mode")] if model.size is not None else [])]
        for label, ranker, aggregator in rankers:
            settings = InferenceSettings(ranker=ranker, aggregator=aggregator, cloud_filter="none")
            accs = []
            for seed in seeds:
                rows = []
                for i, b in enumerate(batches):
                    out = model.estimate(b, settings, generator=torch.Generator().manual_seed(seed + i))
                    rows.append((out["R"], out["t"], b))
                accs.append(accuracy(rows))
            cells = []
            for key in ("5deg2cm", "10deg5cm"):
                v = torch.tensor([100 * a[key] for a in accs])
                cells.append(f"{float(v.mean()):.1f}" + (f" ± {float(v.max() - v.min()) / 2:.1f}" if len(v) > 1 else ""))
            lines.append(f"| {model_name} | {label} | {cells[0]} | {cells[1]} |")
    d = InferenceSettings()
    return (f"### 0. The pipeline users get (`rfmpose eval`'s defaults: K = {d.num_candidates}, H = {d.steps}, "
            f"ρ = {d.keep_ratio:g}, `mode`, {d.refine.passes} refinement pass; seeds {', '.join(map(str, seeds))}: "
            "mean ± half the range)\n"
            "| model | ranking | 5°2cm | 10°5cm |\n|:--|:--|--:|--:|\n" + "\n".join(lines))


def accuracy(rows):
    """Category-averaged accuracies of a list of (R, t, batch)."""
    metric = PoseAccuracy()
    for R, t, batch in rows:
        metric.update({"R": R, "t": t}, batch)
    return metric.summary()["mean"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fm", required=True, help="stage=fm (or stage=scorer) checkpoint")
    parser.add_argument("--ppo", default=None, help="stage=ppo checkpoint (without it: the stage-1 "
                        "ranking × aggregation table only)")
    parser.add_argument("--seeds", default=None, help="evaluation seeds of the ranking × aggregation table "
                        "(default: --seed)")
    parser.add_argument("--steps", default="5,10,20", help="H values")
    parser.add_argument("--ratios", default="0.2,0.4,0.6", help="ρ values of the keep-ratio table")
    parser.add_argument("--max-batches", type=int, default=None)
    parser.add_argument("--output", default=None, help="Markdown file to write")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the data (data=..., data.root=...)")
    args = parser.parse_args(argv)

    t_start = time.time()
    cfg = compose_config("eval", args.overrides)
    dm = build("datamodule", cfg.data)
    dm.prepare_data()
    batches = []
    for i, batch in enumerate(dm.test_dataloader()):
        if args.max_batches is not None and i >= args.max_batches:
            break
        batches.append(batch)
    fm, info = load_pose_model(args.fm, option="--fm")
    if info["stage"] == "ppo":
        raise SystemExit(f"--fm {args.fm}: a stage=ppo checkpoint; pass it as --ppo with its stage-1 --fm")
    batches = [dict(b, points=fm.observe(b["points"])[0]) for b in batches]  # the model's cloud filter
    seeds = [int(x) for x in (args.seeds or str(args.seed)).split(",") if x]
    per_seed = [[(fm.sample(b["points"], K_MAX, 20, generator=torch.Generator().manual_seed(seed + i),
                            score=fm.scorer is not None), b) for i, b in enumerate(batches)] for seed in seeds]
    tables = [aggregation_table(per_seed, seeds),
              ratio_table(fm, per_seed, seeds, [float(r) for r in args.ratios.split(",") if r])]
    if args.ppo is None:
        return _finish(args, argv, batches, [pipeline_table({"Flow": fm}, batches, seeds), *tables], t_start)
    ppo, _ = load_pose_model(args.ppo, expect_stage="ppo", option="--ppo")
    tables.insert(0, pipeline_table({"Flow": fm, "RL": ppo}, batches, seeds))
    steps_list = [int(s) for s in args.steps.split(",")]
    markley = build("aggregator", "markley")
    rankers = {name: build("ranker", name) for name in ("none", "value", "random", "oracle", "box_fit")}

    cands = {}  # (model, H) -> list of (R, t, v_rot, v_trans, size, batch)
    for model_name, module in (("Flow", fm), ("RL", ppo)):
        for h in steps_list:
            cands[model_name, h] = [
                (*sample(module, b, h, ppo, args.seed + i), b) for i, b in enumerate(batches)
            ]

    def variant(model: str, h: int, ranker: str, rho: float, k: int = K_MAX):
        rows = []
        for R, t, vr, vt, size, b in cands[model, h]:
            rr, tt = rank_and_aggregate(
                R[:, :k], t[:, :k], rankers[ranker], markley, rho, vr[:, :k], vt[:, :k], b, size=size
            )
            rows.append((rr, tt, b))
        return accuracy(rows)

    def single_samples(model: str, h: int):
        """Accuracy of one candidate alone, averaged over the K candidates (less noisy than one
        random draw per object)."""
        per_index = [accuracy([(R[:, j], t[:, j], b) for R, t, _, _, _, b in cands[model, h]]) for j in range(K_MAX)]
        return {key: sum(acc[key] for acc in per_index) / K_MAX for key in per_index[0]}

    h_main = max(steps_list)
    baseline = build("estimator", "centroid")
    base = accuracy([(*(lambda o: (o["R"], o["t"]))(baseline.estimate_samples(b)), b) for b in batches])
    t1 = [
        ("baseline: centroid", base),
        ("Flow + mean", variant("Flow", h_main, "none", 1.0)),
        ("Flow + value", variant("Flow", h_main, "value", 0.6)),
        ("RL + mean", variant("RL", h_main, "none", 1.0)),
        ("RL + value", variant("RL", h_main, "value", 0.6)),
    ]
    if all(c[4] is not None for model in ("Flow", "RL") for c in cands[model, h_main]):  # size heads
        t1 += [("Flow + box fit", variant("Flow", h_main, "box_fit", 0.6)),
               ("RL + box fit", variant("RL", h_main, "box_fit", 0.6))]
    tables.append(format_table(t1, title=f"### 1. Effect of RL refinement, the paper's pipeline (K = {K_MAX}, "
                                         f"H = {h_main}, ρ = 60%, Markley mean, no refinement pass; accuracy %)"))
    t2 = [
        ("random single sample", variant("RL", h_main, "random", 1.0 / K_MAX)),
        ("random single sample, Flow (reference)", variant("Flow", h_main, "random", 1.0 / K_MAX)),
        (f"each single sample (mean over the {K_MAX})", single_samples("RL", h_main)),
        ("each single sample, Flow (reference)", single_samples("Flow", h_main)),
        ("random + mean (ρ = 60%)", variant("RL", h_main, "random", 0.6)),
        ("value + mean (ρ = 60%)", variant("RL", h_main, "value", 0.6)),
        ("ground-truth oracle + mean (ρ = 60%)", variant("RL", h_main, "oracle", 0.6)),
    ]
    tables.append(format_table(t2, title=f"### 2. Ranking strategies (RL, K = {K_MAX}, H = {h_main}, accuracy %)"))
    grid_rows = []
    for k in (10, 30, 50):
        row = {}
        for rho in (0.2, 0.4, 0.6, 0.8, 1.0):
            row[f"rho{int(rho * 100)}"] = variant("RL", h_main, "value", rho, k)["10deg5cm"]
        grid_rows.append((f"K = {k}", row))
    header = "| K | ρ = 20% | 40% | 60% | 80% | 100% |\n|:--|--:|--:|--:|--:|--:|"
    lines = [f"| {name} | " + " | ".join(f"{100 * v:.1f}" for v in row.values()) + " |" for name, row in grid_rows]
    tables.append(f"### 3. K × ρ (RL + value, H = {h_main}, accuracy % at 10°5cm)\n" + header + "\n" + "\n".join(lines))
    t4 = []
    for model in ("Flow", "RL"):
        for h in steps_list:
            t4.append((f"{model} + mean, H = {h}", variant(model, h, "none", 1.0)))
        for h in steps_list:
            t4.append((f"{model} + value, H = {h}", variant(model, h, "value", 0.6)))
    tables.append(format_table(t4, title=f"### 4. Integration steps H (K = {K_MAX}, accuracy %)"))

    # Where the candidates are: near the truth, off, or in another basin (a flipped mug, a lid
    # read as a base); stage 2 should tighten the first without emptying the last.
    basin_lines = []
    for model in ("Flow", "RL"):
        errs = []
        for R, _, _, _, _, b in cands[model, h_main]:
            k = R.shape[1]
            handle = b.get("handle_visible", True)
            handle = handle[:, None].expand(-1, k) if torch.is_tensor(handle) else handle
            category = torch.as_tensor(b["category"])[:, None].expand(-1, k)
            errs.append(rotation_error_deg(R, b["R"][:, None].expand_as(R), category, handle).flatten())
        e = torch.cat(errs)
        near = e[e < 30]
        basin_lines.append(f"| {model} | {100 * float((e < 5).float().mean()):.1f} | "
                           f"{100 * float(((e >= 5) & (e < 30)).float().mean()):.1f} | {100 * float((e >= 30).float().mean()):.1f} | "
                           f"{float(near.median()):.2f} |")
    tables.append(f"### 5. Candidate rotation errors (K = {K_MAX}, H = {h_main}, % of all candidates)\n"
                  "| model | < 5° | 5–30° | ≥ 30° | median of those < 30° (°) |\n|:--|--:|--:|--:|--:|\n" + "\n".join(basin_lines))

    return _finish(args, argv, batches, tables, t_start)


def _cell(per_seed, ranker, aggregator, rho) -> str:
    """``5°2cm · 10°5cm`` of one ranking and aggregation over the seeds' candidates (mean ± half
    the range)."""
    accs = [accuracy([(*rank_and_aggregate(c["R"], c["t"], ranker, aggregator, rho, *learned_scores(ranker, c),
                                           batch=b, size=c.get("size")), b) for c, b in cands])
            for cands in per_seed]
    cell = []
    for key in ("5deg2cm", "10deg5cm"):
        v = torch.tensor([100 * a[key] for a in accs])
        cell.append(f"{float(v.mean()):.1f}" + (f" ± {float(v.max() - v.min()) / 2:.1f}" if len(v) > 1 else ""))
    return " · ".join(cell)


def aggregation_table(per_seed, seeds: list[int]) -> str:
    """Stage-1 ranking × aggregation on the same K_MAX candidates per seed (H = 20, ρ = 60 %):
    5°2cm and 10°5cm, mean ± half the range over the seeds."""
    lines = []
    for ranker_name, rho in (("none", 1.0), ("box_fit", 0.6)):
        ranker = build("ranker", ranker_name)
        cells = [_cell(per_seed, ranker, build("aggregator", agg), rho) for agg in ("mean", "markley", "mode")]
        lines.append(f"| `{ranker_name}` | " + " | ".join(cells) + " |")
    return (f"### Stage-1 ranking × aggregation (K = {K_MAX}, H = 20, 5°2cm · 10°5cm %, evaluation seeds "
            f"{', '.join(map(str, seeds))}: mean ± half the range)\n"
            "| ranker | `aggregator=mean` | `markley` | `mode` |\n|:--|:--|:--|:--|\n" + "\n".join(lines))


def ratio_table(model, per_seed, seeds: list[int], ratios: list[float]) -> str:
    """Keep ratio ρ × ranker (``box_fit``, ``scorer`` with a scorer, ``oracle``) with ``mode`` on the
    same candidates: 5°2cm and 10°5cm, mean ± half the range over the seeds."""
    names = ["box_fit"] + (["scorer"] if model.scorer is not None else []) + ["oracle"]
    mode = build("aggregator", "mode")
    lines = [f"| `{name}` | " + " | ".join(_cell(per_seed, build("ranker", name), mode, rho) for rho in ratios) + " |"
             for name in names]
    return (f"### Keep ratio ρ × ranker (K = {K_MAX}, H = 20, `aggregator=mode`, 5°2cm · 10°5cm %, evaluation seeds "
            f"{', '.join(map(str, seeds))}: mean ± half the range)\n"
            "| ranker | " + " | ".join(f"ρ = {rho:g}" for rho in ratios) + " |\n|:--|" + ":--|" * len(ratios) + "\n"
            + "\n".join(lines))


def _finish(args, argv, batches, tables, t_start) -> int:
    n = sum(b["points"].shape[0] for b in batches)
    from rfmpose.machine import describe

    machine = describe("cpu")
    cmd = "python tools/ablations.py " + " ".join(sys.argv[1:] if argv is None else argv)
    text = (
        f"Test objects: {n}. Machine: {machine}. Wall time: {time.time() - t_start:.0f} s.\n\n"
        f"Command: `{cmd}`\n\n" + "\n\n".join(tables) + "\n"
    )
    print(text)
    if args.output:
        write_text(args.output, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
