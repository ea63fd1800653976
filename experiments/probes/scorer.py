"""Does a candidate scorer fitted to the frozen flow's own candidates rank them (``findings/scorer.md``)?

The probe that led to ``stage=scorer`` (docs/training.md). The stage-2 critic ranks no better
than chance, while the ground-truth oracle keeping 60 % is 6 points above the box fit: good
candidates exist. This probe fits a scorer by supervised learning instead of PPO, as
``stage=scorer`` does (the product's network, frames and listwise loss), and compares it with the
stage-2 critic's network fitted the same way (``--net critic``: the critic's own inputs, the
state, t = 1, the global feature and the cloud in the candidate's frame scaled by the cloud's
radius). It then ranks the test candidates at several ρ, and after the box fit.

    python experiments/probes/scorer.py [--ckpt CKPT] [--steps 1500] [--save scorer.pt] [--load scorer.pt]

Prints per category 5°2cm and 10°5cm on the test split for box fit + mode (the defaults) and the
scorer at several ρ with ``mode`` and ``markley``, all on the same candidates, for clean clouds
and under the detector model (strength 1).
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import nn

from rfmpose.categories import CATEGORIES
from rfmpose.cli import compose_config
from rfmpose.inference.checkpoints import load_pose_model
from rfmpose.inference.pipeline import build_component, build_ranker, candidate_errors, rank_candidates
from rfmpose.inference.rankers import keep_count, top_k_mask
from rfmpose.metrics.errors import pose_errors
from rfmpose.models.scorer import FramePointNetScorer, candidate_frames, listwise_loss
from rfmpose.registry import build


class CriticScorer(nn.Module):
    """The stage-2 critic's network (:class:`rfmpose.models.critic.Critic`) used as a scorer of
    final states (t = 1), its points read as :meth:`PoseModel.critic_values` reads them."""

    def __init__(self, fm, num_points: int) -> None:
        super().__init__()
        from rfmpose.models.critic import Critic

        self.net = Critic(fm.encoder.feature_dim, fm.pose.dim, num_points=num_points)

    def scores(self, points, c) -> torch.Tensor:
        b, k = c["x"].shape[:2]
        p = self.net.select_points(points)
        centroid = points.mean(1)
        scale = (points - centroid[:, None]).norm(dim=-1).mean(1).clamp_min(1e-6)
        local = torch.einsum("bkji,bknj->bkni", c["R"], p[:, None] - c["t"][:, :, None]) / scale[:, None, None, None]
        cond = self.net.condition(c["feature"])[:, None].expand(-1, k, -1)
        return self.net(c["x"].flatten(0, 1), 1.0, cond.flatten(0, 1), local.flatten(0, 1)).view(b, k, 2)


def score(scorer, points, c, num_points):
    """Scores ``(B, K, 2)`` of candidates ``c`` (a :meth:`PoseModel.sample` output)."""
    if isinstance(scorer, CriticScorer):
        return scorer.scores(points, c)
    local, half = candidate_frames(points, c["R"], c["t"], c["size"], num_points)
    return scorer(local.flatten(0, 1), half.flatten(0, 1)).view(*c["R"].shape[:2], 2)


def train(fm, steps: int, seed: int, data: list[str], num_points: int, k: int, net: str) -> nn.Module:
    """The scorer after ``steps`` steps on the bundled recipe's training split (detector noise)."""
    torch.manual_seed(seed)
    cfg = compose_config("fit", ["experiment=bundled", *data])
    dm = build("datamodule", cfg.data)
    dm.setup("fit")
    scorer = FramePointNetScorer(num_points) if net == "scorer" else CriticScorer(fm, num_points)
    opt = torch.optim.AdamW(scorer.parameters(), lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=steps, pct_start=0.05)
    g = torch.Generator().manual_seed(seed)
    step, start, diag = 0, time.time(), []
    while step < steps:
        for batch in dm.train_dataloader():
            with torch.no_grad():
                points = fm.observe(batch["points"])[0]
                c = fm.sample(points, k, 20, generator=g)
                rot_err, trans_err = candidate_errors(c["R"], c["t"], batch)
            s = score(scorer, points, c, num_points)
            loss = listwise_loss(s[..., 0], rot_err.float(), 5.0) + listwise_loss(s[..., 1], trans_err.float(), 1.0)
            opt.zero_grad(), loss.backward(), opt.step(), sched.step()
            step += 1
            with torch.no_grad():  # error of the top-scored candidate, and of the average candidate
                top = s.argmax(1, keepdim=True)
                diag.append(torch.stack([rot_err.float().gather(1, top[..., 0]).mean(), rot_err.float().mean(),
                                         trans_err.float().gather(1, top[..., 1]).mean(), trans_err.float().mean()]))
            if step % 50 == 0:
                d = torch.stack(diag).mean(0)
                diag.clear()
                print(f"step {step} loss {loss.item():.4f} rot top/mean {d[0]:.2f}/{d[1]:.2f} deg "
                      f"trans top/mean {d[2]:.2f}/{d[3]:.2f} cm {time.time() - start:.0f}s", flush=True)
            if step >= steps:
                break
    return scorer.eval()


@torch.no_grad()
def evaluate(fm, scorer, strength: float, data: list[str], num_points: int, ratios) -> dict[str, list[float]]:
    """Per-category 5°2cm / 10°5cm (and means) of each pipeline on the same candidates."""
    cfg = compose_config("eval", data + ([] if strength == 0 else [f"data.mask_noise.strength={strength}"]))
    dm = build("datamodule", cfg.data)
    dm.setup("test")
    aggs = {a: build_component("aggregator", a) for a in ("mode", "markley")}
    box = build_ranker("box_fit")
    rows: dict[str, list] = {}
    for i, batch in enumerate(dm.test_dataloader()):
        points = fm.observe(batch["points"])[0]
        c = fm.sample(points, 50, 20, generator=torch.Generator().manual_seed(i))
        R, t = c["R"], c["t"]
        s = score(scorer, points, c, num_points)
        bw = rank_candidates(R, t, box, 0.6, batch=dict(points=points), size=c["size"])[2:]
        pipes = {"box_fit+mode": aggs["mode"](R, t, *bw)}
        for rho in ratios:
            keep = keep_count(R.shape[1], rho)
            w = (top_k_mask(s[..., 0], keep), top_k_mask(s[..., 1], keep))
            for name, agg in aggs.items():
                pipes[f"scorer {rho:g}+{name}"] = agg(R, t, *w)
            # box fit first (ρ = 0.6), then the scorer among the kept
            sb = torch.where(bw[0] > 0, s[..., 0], torch.full_like(s[..., 0], -1e9))
            tb = torch.where(bw[1] > 0, s[..., 1], torch.full_like(s[..., 1], -1e9))
            pipes[f"box 0.6 → scorer {rho:g}+mode"] = aggs["mode"](R, t, top_k_mask(sb, keep), top_k_mask(tb, keep))
        for name, (Rp, tp) in pipes.items():
            rows.setdefault(name, []).append((*pose_errors(Rp.double(), tp.double(), batch["R"].double(),
                                                           batch["t"].double(), batch["category"],
                                                           batch["handle_visible"]), batch["category"]))
    print(f"\ndetector strength {strength}: 5°2cm / 10°5cm")
    print("pipeline | " + " | ".join(CATEGORIES) + " | mean")
    table = {}
    for name, r in rows.items():
        rot, trans, cat = (torch.cat([x[j] for x in r]) for j in range(3))
        cells = []
        for ci in range(len(CATEGORIES)):
            m = cat == ci
            cells.append((100 * ((rot[m] <= 5) & (trans[m] <= 2)).double().mean().item(),
                          100 * ((rot[m] <= 10) & (trans[m] <= 5)).double().mean().item()))
        seen = [x for x in cells if x[0] == x[0]]  # categories in the split
        mean = [sum(x[j] for x in seen) / len(seen) for j in range(2)]
        table[name] = [v for x in cells for v in x] + mean
        print(f"{name} | " + " | ".join(f"{a:.1f}/{b:.1f}" for a, b in cells) + f" | {mean[0]:.1f}/{mean[1]:.1f}",
              flush=True)
    return table


def main(argv: list[str] | None = None) -> dict[str, dict[str, list[float]]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", default="rfmpose/assets/default_model.ckpt")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--points", type=int, default=128, help="cloud points read per candidate")
    parser.add_argument("--train-candidates", type=int, default=50)
    parser.add_argument("--ratios", default="0.1,0.2,0.4")
    parser.add_argument("--strengths", default="0,1")
    parser.add_argument("--net", choices=("scorer", "critic"), default="scorer")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--save", default=None)
    parser.add_argument("--load", default=None)
    parser.add_argument("--root", default=None, help="synthetic world (default: the default world)")
    args = parser.parse_args(argv)
    data = [] if args.root is None else [f"data.root={args.root}"]
    if args.threads:
        torch.set_num_threads(args.threads)
    fm, _ = load_pose_model(args.ckpt)
    fm.eval()
    if args.load:
        scorer = FramePointNetScorer(args.points) if args.net == "scorer" else CriticScorer(fm, args.points)
        scorer.load_state_dict(torch.load(args.load))
        scorer.eval()
    else:
        scorer = train(fm, args.steps, args.seed, data, args.points, args.train_candidates, args.net)
    if args.save:
        torch.save(scorer.state_dict(), args.save)
    ratios = [float(r) for r in args.ratios.split(",")]
    return {f"strength {s}": evaluate(fm, scorer, float(s), data, args.points, ratios)
            for s in args.strengths.split(",")}


if __name__ == "__main__":
    main()
