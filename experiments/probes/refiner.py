"""Does a pose refiner after the flow lift the asymmetric classes (``findings/refiner.md``)?

A small PointNet reads the cloud in the frame of a pose hypothesis (``q = Rᵀ(p − t)``, not
centred, so the offset of the points from the hypothesised centre is visible) and predicts the
correction (6D rotation, translation in that frame). It is trained on ground-truth poses
perturbed at random, with the flow model frozen and not used; at test time it corrects the
flow's aggregated estimate, once or several times.

    python experiments/probes/refiner.py [--ckpt CKPT] [--steps 2500] [--save refiner.pt] [--load refiner.pt]

Prints per category 5°2cm and 10°5cm of the flow's estimate and after each refinement pass,
on clean clouds and under the detector model (strength 1), with the defaults' ranking
(``auto`` + Markley) and, for a model with a size head, ``box_fit`` + ``mode``.
"""

from __future__ import annotations

import argparse
import math
import time

import torch
from torch import nn

from rfmpose.categories import CATEGORIES
from rfmpose.cli import compose_config
from rfmpose.geometry.rotations import axis_angle_to_matrix, matrix_to_rot6d, rot6d_to_matrix
from rfmpose.inference.checkpoints import load_pose_model
from rfmpose.metrics.errors import pose_errors, symmetric_mask
from rfmpose.registry import build


def _block(i: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, o), nn.LayerNorm(o), nn.ReLU())


class Refiner(nn.Module):
    """Correction ``(ΔR, Δt)`` of a hypothesis from the cloud in its frame (decimetres)."""

    def __init__(self) -> None:
        super().__init__()
        self.first = nn.Sequential(_block(3, 64), _block(64, 128))
        self.second = _block(256, 256)
        self.head = nn.Sequential(_block(256, 256), nn.Linear(256, 9))
        nn.init.zeros_(self.head[-1].weight), nn.init.zeros_(self.head[-1].bias)
        self.register_buffer("eye6", matrix_to_rot6d(torch.eye(3)))

    def forward(self, local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.first(local * 10.0)
        h = torch.cat([h, h.amax(1, keepdim=True).expand_as(h)], -1)
        out = self.head(self.second(h).amax(1))
        return rot6d_to_matrix(self.eye6 + out[:, :6]), out[:, 6:] / 10.0


def apply(refiner: Refiner, points, R, t):
    """One refinement pass of hypotheses ``(R, t)`` for clouds ``points``."""
    local = torch.einsum("bji,bnj->bni", R, points[:, ::2] - t[:, None])  # 256 of the 512 points
    dR, dt = refiner(local)
    return R @ dR, t + torch.einsum("bij,bj->bi", R, dt)


def perturb(R, t, g):
    """Hypotheses around the truth: rotation |N|·(5° or 20°), translation N(0, 0.5 or 3 cm)."""
    b = R.shape[0]
    wide = torch.rand(b, 1, generator=g) < 0.5
    axis = torch.nn.functional.normalize(torch.randn(b, 3, generator=g), dim=-1)
    angle = torch.randn(b, 1, generator=g).abs() * torch.where(wide, 20.0, 5.0)
    Rh = axis_angle_to_matrix(axis * torch.deg2rad(angle)) @ R
    th = t + torch.randn(b, 3, generator=g) * torch.where(wide, 0.03, 0.005)
    return Rh, th


def loss_fn(R, t, R_gt, t_gt, sym):
    """Chordal rotation loss (y axis only for symmetric objects) + L1 translation in dm."""
    full = (R - R_gt).abs().sum((-1, -2))
    yax = (R[..., 1] - R_gt[..., 1]).abs().sum(-1) * 3.0
    return torch.where(sym, yax, full).mean() + (10 * (t - t_gt)).abs().sum(-1).mean()


def train(fm, steps: int, seed: int, data: list[str]) -> Refiner:
    """The refiner after ``steps`` steps on the training split of the bundled recipe's data
    (its detector-noise training included), with the model's cloud filter."""
    torch.manual_seed(seed)
    cfg = compose_config("fit", ["experiment=bundled", *data])
    dm = build("datamodule", cfg.data)
    dm.setup("fit")
    refiner = Refiner()
    opt = torch.optim.AdamW(refiner.parameters(), lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=steps, pct_start=0.05)
    g = torch.Generator().manual_seed(seed)
    step, start = 0, time.time()
    while step < steps:
        for batch in dm.train_dataloader():
            points = fm.observe(batch["points"])[0].repeat(2, 1, 1)
            R_gt, t_gt = batch["R"].float().repeat(2, 1, 1), batch["t"].float().repeat(2, 1)
            sym = symmetric_mask(batch["category"], batch["handle_visible"]).repeat(2)
            Rh, th = perturb(R_gt, t_gt, g)
            R, t = apply(refiner, points, Rh, th)
            loss = loss_fn(R, t, R_gt, t_gt, sym)
            opt.zero_grad(), loss.backward(), opt.step(), sched.step()
            step += 1
            if step % 100 == 0:
                print(f"step {step} loss {loss.item():.4f} {time.time() - start:.0f}s", flush=True)
            if step >= steps:
                break
    return refiner.eval()


@torch.no_grad()
def evaluate(fm, refiner, strength: float, passes: int, ranker: str, aggregator: str,
             data: list[str]) -> dict[int, list[float]]:
    """Per-category 5°2cm and 10°5cm (and their means) after 0 … ``passes`` passes, printed
    and returned as ``{passes: [5°2cm, 10°5cm of each category ..., means]}``."""
    cfg = compose_config("eval", data + ([] if strength == 0 else [f"data.mask_noise.strength={strength}"]))
    dm = build("datamodule", cfg.data)
    dm.setup("test")
    rows = {p: [] for p in range(passes + 1)}
    for i, batch in enumerate(dm.test_dataloader()):
        out = fm.estimate(batch, {"ranker": ranker, "aggregator": aggregator}, generator=torch.Generator().manual_seed(i))
        points = fm.observe(batch["points"])[0]
        R, t = out["R"], out["t"]
        for p in range(passes + 1):
            if p:
                R, t = apply(refiner, points, R, t)
            rows[p].append((*pose_errors(R.double(), t.double(), batch["R"].double(), batch["t"].double(),
                                         batch["category"], batch["handle_visible"]), batch["category"]))
    print(f"\n{ranker} + {aggregator}, detector strength {strength}: 5°2cm / 10°5cm")
    print("passes | " + " | ".join(CATEGORIES) + " | mean")
    table = {}
    for p, r in rows.items():
        rot, trans, cat = (torch.cat([x[j] for x in r]) for j in range(3))
        cells = []
        for c in range(len(CATEGORIES)):
            m = cat == c
            if not m.any():
                cells.append((float("nan"), float("nan")))
                continue
            cells.append((100 * ((rot[m] <= 5) & (trans[m] <= 2)).double().mean(),
                          100 * ((rot[m] <= 10) & (trans[m] <= 5)).double().mean()))
        seen = [x for x in cells if x[0] == x[0]]
        mean = [sum(float(x[j]) for x in seen) / len(seen) for j in range(2)]
        table[p] = [float(v) for x in cells for v in x] + mean
        print(f"{p} | " + " | ".join(f"{a:.1f}/{b:.1f}" for a, b in cells) + f" | {mean[0]:.1f}/{mean[1]:.1f}")
    return table


def main(argv: list[str] | None = None) -> dict[str, dict[int, list[float]]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", default="rfmpose/assets/default_model.ckpt")
    parser.add_argument("--steps", type=int, default=2500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--passes", type=int, default=3)
    parser.add_argument("--save", default=None)
    parser.add_argument("--load", default=None)
    parser.add_argument("--root", default=None, help="synthetic world (default: the default world)")
    args = parser.parse_args(argv)
    data = [] if args.root is None else [f"data.root={args.root}"]
    fm, _ = load_pose_model(args.ckpt)
    if args.load:
        refiner = Refiner()
        refiner.load_state_dict(torch.load(args.load))
        refiner.eval()
    else:
        refiner = train(fm, args.steps, args.seed, data)
    if args.save:
        torch.save(refiner.state_dict(), args.save)
    results = {f"auto+markley@{s:g}": evaluate(fm, refiner, s, args.passes, "auto", "markley", data)
               for s in (0.0, 1.0)}
    if fm.size is not None:  # box_fit reads the predicted size
        results["box_fit+mode@0"] = evaluate(fm, refiner, 0.0, args.passes, "box_fit", "mode", data)
    return results


if __name__ == "__main__":
    main()
