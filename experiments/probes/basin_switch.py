"""Can one-step exploration move a candidate to another basin? Noise of σ at one step, per step.

    python experiments/probes/basin_switch.py --fm A.ckpt [--sigmas 0.2 1 2 4] [--steps 0 2 5 10]

For the test objects of the default synthetic world, G prior draws per object, the flow's
noise-free path (H = 20) and, for each σ and step h, the same path with one Gaussian action of
σ drawn at step h (stage 2's one-step exploration, ``ppo.exploration=one_step``). It prints,
per (σ, h): the median rotation change of the final pose, the share of noisy trajectories whose
basin (within 30° of the truth or not) differs from their noise-free twin's, and the share of
groups of 8 (one prior draw, 8 noisy twins) in which both basins occur, the case where the
group baseline can teach the early velocity which basin to take.
``experiments/findings/ppo.md`` ("Exploration that changes basins") reports what it found.
"""

from __future__ import annotations

import argparse
import sys


def _final(model, cond, centroid, batch, x, h, step, sigma, generator):
    import torch

    from rfmpose.training.ppo.objectives import symmetric_for, vector_pose_errors

    for i in range(h):
        a = model.velocity.velocity(x, i / h, cond)
        if i == step:
            a = a + sigma * torch.randn(a.shape, generator=generator)
        x = x + a / h
    return vector_pose_errors(model.pose, x, centroid, batch["R"], batch["t"], symmetric_for(batch))[0], x


def _rows(args) -> list[str]:
    import torch

    from rfmpose.cli import compose_config
    from rfmpose.geometry import rotations as rot
    from rfmpose.inference.checkpoints import load_pose_model
    from rfmpose.registry import build

    torch.set_num_threads(args.threads)
    cfg = compose_config("eval", [f"data.root={args.root}"])
    dm = build("datamodule", cfg.data)
    dm.prepare_data()
    model, _ = load_pose_model(args.fm)
    gen = torch.Generator().manual_seed(args.seed)
    stats: dict[tuple, dict[str, list]] = {}
    h, group = 20, 8
    with torch.no_grad():
        for n, batch in enumerate(dm.test_dataloader()):
            if n >= args.batches:
                break
            points = model.observe(batch["points"])[0]
            b = points.shape[0]
            cond = model.velocity.condition(model.encoder(points))
            centroid = points.mean(1)
            x0 = torch.randn(b, args.draws, model.pose.dim, generator=gen).repeat_interleave(group, 1)
            err0, x_free = _final(model, cond, centroid, batch, x0, h, -1, 0.0, gen)
            R_free, _ = model.pose.decode(x_free, centroid[:, None])
            for sigma in args.sigmas:
                for step in args.steps:
                    err, x = _final(model, cond, centroid, batch, x0, h, step, sigma, gen)
                    R, _ = model.pose.decode(x, centroid[:, None])
                    moved = torch.rad2deg(rot.rotation_error(R, R_free, torch.zeros(R.shape[:2], dtype=torch.bool)))
                    switched = (err < 30) != (err0 < 30)
                    right = (err < 30).reshape(b, args.draws, group).float().mean(-1)
                    split = ((right > 0) & (right < 1)).float()
                    s = stats.setdefault((sigma, step), {"moved": [], "switched": [], "split": []})
                    s["moved"].append(moved.flatten())
                    s["switched"].append(switched.float().flatten())
                    s["split"].append(split.flatten())
    rows = []
    for (sigma, step), s in stats.items():
        v = {key: torch.cat(val) for key, val in s.items()}
        rows.append(f"| {sigma:g} | {step} | {float(v['moved'].median()):.2f} | {100 * v['switched'].mean():.1f} | "
                    f"{100 * v['split'].mean():.1f} |")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fm", required=True, help="stage-1 checkpoint (or bundled)")
    ap.add_argument("--root", default="data_cache/synth/default")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.2, 1.0, 2.0, 4.0])
    ap.add_argument("--steps", type=int, nargs="+", default=[0, 2, 5, 10])
    ap.add_argument("--draws", type=int, default=4, help="prior draws (groups) per object")
    ap.add_argument("--batches", type=int, default=4, help="test batches (of the eval batch size)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    print("| σ | noisy step h | final rotation moved, median (°) | basin switched (% of trajectories) | "
          "groups with both basins (%) |\n|--:|--:|--:|--:|--:|")
    print("\n".join(_rows(args)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
