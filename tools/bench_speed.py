"""Inference speed of RFM-Pose: latency, throughput, the H = 500 reference, scaling and GFLOP/s.

Usage::

    python tools/bench_speed.py                          # the bundled model, CPU, full run
    python tools/bench_speed.py --untrained --quick      # an untrained default-config model
    python tools/bench_speed.py --ckpt RUN/checkpoints/last.ckpt --device cuda --output gpu.md

Everything is measured in one run on one machine and printed as Markdown (``--output`` also
writes it to a file):

1. the machine (CPU model, cores, torch threads, device);
2. per-object latency (median, p90; one object per call) and throughput (``--batch`` objects
   per call) for K = 50 at H = 5, 10, 20, with the encoder, the sampling and the
   ranking/aggregation timed separately, plus the same network at H = 500 (GenPose's step
   count) as the in-run reference and the speed-up against it;
3. the full :class:`rfmpose.PoseEstimator` call (validation and resampling included);
4. scaling of latency with K, with the number of points N and with the objects per call;
5. the pipeline's achieved GFLOP/s (matmul/conv FLOPs counted by
   ``torch.utils.flop_counter``) against a large matmul's GFLOP/s measured in the same run.

The staged timing re-runs the model's own ``estimate`` steps one by one (encoder → Euler
integration → critic + ranker + aggregator); before timing it is checked to give the same poses
as ``PoseModel.estimate`` with the same seed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rfmpose.inference.pipeline import rank_and_aggregate  # noqa: E402


# -- machine ---------------------------------------------------------------------------------
def machine(device: str) -> list[tuple[str, str]]:
    from rfmpose.machine import cpu_model

    cpu = cpu_model()
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        usable = os.cpu_count()
    rows = [("CPU", cpu), ("cores", f"{os.cpu_count()} logical, {usable} usable by this process"),
            ("torch", f"{torch.__version__}, {torch.get_num_threads()} threads"),
            ("device", device)]
    if device.startswith("cuda"):
        rows.append(("GPU", torch.cuda.get_device_name(device)))
    return rows


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# -- model -----------------------------------------------------------------------------------
def build_untrained(stage: str, device: str) -> Any:
    """A model of the default config (``rfmpose fit stage=fm``), randomly initialised."""
    from rfmpose.cli import compose_config
    from rfmpose.training.fm import FlowMatchingModule

    torch.manual_seed(0)
    cfg = compose_config("fit", ["stage=fm"])
    fm = FlowMatchingModule.from_config(cfg)
    # The last head layers start at zero; give them small weights so the numbers flow as in a
    # trained model (the cost is the same either way).
    with torch.no_grad():
        for net in (fm.net, fm.ema_net):
            for p in net.parameters():
                if torch.count_nonzero(p) == 0:
                    p.normal_(0.0, 0.01)
    model = fm.ema_net
    if stage == "ppo":
        from rfmpose.training.ppo import PPOModule

        ppo = PPOModule(fm.net.spec)
        ppo.net.copy_networks(fm.ema_net)
        model = ppo.net
    return model.eval().to(device), int(cfg.data.num_points)


class Staged:
    """The steps of :meth:`PoseModel.estimate` one by one, each timed."""

    def __init__(self, model: Any, ranker: Any, aggregator: Any, keep_ratio: float) -> None:
        self.m, self.ranker, self.aggregator, self.keep_ratio = model, ranker, aggregator, keep_ratio
        self.score = model.critic is not None and getattr(ranker, "uses_scores", False)

    @torch.no_grad()
    def __call__(self, points: torch.Tensor, k: int, h: int, gen: torch.Generator) -> tuple[dict, list[float]]:
        dev, m = points.device, self.m
        marks = [time.perf_counter()]
        feature = m.encoder(points)
        cond = m.velocity.condition(feature)
        centroid = points.mean(1)
        sync(dev)
        marks.append(time.perf_counter())
        b, d = points.shape[0], m.pose.dim
        x0 = torch.randn(b, k, d, generator=gen, dtype=points.dtype).to(dev)
        out = m.integrator(lambda x, t: m.velocity.velocity(x, t, cond), x0, 0.0, 1.0, steps=h, return_path=self.score)
        x = out[-1] if self.score else out
        R, t = m.pose.decode(x, centroid[:, None])
        sync(dev)
        marks.append(time.perf_counter())
        v_rot = v_trans = None
        if self.score:
            values = m.critic_values(out[-2], (h - 1) * (1.0 / h), m.critic_context(feature, points))
            v_rot, v_trans = values[..., 0], values[..., 1]
        Rf, tf = rank_and_aggregate(R, t, self.ranker, self.aggregator, self.keep_ratio, v_rot, v_trans)
        sync(dev)
        marks.append(time.perf_counter())
        return {"R": Rf, "t": tf}, [1e3 * (b_ - a_) for a_, b_ in zip(marks, marks[1:])]


def clouds(b: int, n: int, device: torch.device, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(b, n, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 0.8])
    return pts.to(device)


def timed(fn, repeats: int, warmup: int = 1) -> list[list[float]]:
    """Per-run lists of stage milliseconds after ``warmup`` untimed runs."""
    for _ in range(warmup):
        fn()
    return [fn() for _ in range(repeats)]


def p90(xs: list[float]) -> float:
    return float(np.percentile(xs, 90))


# -- main ------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", help="checkpoint (default: the bundled model)")
    ap.add_argument("--untrained", action="store_true", help="an untrained model of the default config")
    ap.add_argument("--stage", choices=("fm", "ppo"), default="ppo", help="stage of --untrained (ppo: with critic)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    ap.add_argument("--quick", action="store_true", help="few repeats and settings: checks the script works")
    ap.add_argument("--batch", type=int, help="objects per call of the throughput rows (default 32; quick 8)")
    ap.add_argument("--repeats", type=int, help="timed runs per setting (default 20; quick 3)")
    ap.add_argument("--output", help="also write the Markdown to this file")
    args = ap.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    quick = args.quick
    reps = args.repeats or (3 if quick else 20)
    batch = args.batch or (8 if quick else 32)
    device = torch.device(args.device)

    from rfmpose.api import PoseEstimator

    if args.untrained:
        model, n_points = build_untrained(args.stage, args.device)
        api = PoseEstimator(model, device=device, num_points=n_points, stage=args.stage, source="untrained")
        source = f"untrained default config (stage {args.stage})"
    else:
        from rfmpose.errors import UserError

        try:
            api = PoseEstimator.from_checkpoint(args.ckpt, device=args.device)
        except UserError as exc:
            print(f"bench_speed: error: {exc} (or time an untrained model with --untrained)", file=sys.stderr)
            return 2
        model, n_points = api.model, api.num_points
        source = api.source
    staged = Staged(model, api.ranker, api.aggregator, keep_ratio=0.6)
    n_params = sum(p.numel() for p in model.parameters())

    # The staged pipeline must be the model's estimate.
    pts = clouds(3, n_points, device)
    ref = model.estimate({"points": pts}, 50, 5, ranker=api.ranker, aggregator=api.aggregator, keep_ratio=0.6,
                         generator=torch.Generator().manual_seed(1))
    got, _ = staged(pts, 50, 5, torch.Generator().manual_seed(1))
    if not (torch.allclose(ref["R"], got["R"], atol=1e-5) and torch.allclose(ref["t"], got["t"], atol=1e-6)):
        print("staged timing does not reproduce PoseModel.estimate; refusing to report", file=sys.stderr)
        return 1

    out: list[str] = ["## Inference speed (`tools/bench_speed.py" + (" --quick" if quick else "") + "`)", ""]
    out += ["| machine | |", "|---|---|"]
    out += [f"| {k} | {v} |" for k, v in machine(args.device)]
    out += [f"| model | {source}; {n_params / 1e6:.2f} M parameters; N = {n_points} points |",
            f"| timing | median and p90 over {reps} runs after a warm-up; K = 50, ρ = 0.6 |", ""]

    def run_stage(b: int, k: int, h: int, n: int, r: int) -> list[list[float]]:
        p = clouds(b, n, device, seed=b + n)
        g = torch.Generator().manual_seed(0)
        return timed(lambda: staged(p, k, h, g)[1], r)

    # 1. latency and throughput per H
    out += ["### Latency (one object per call) and throughput (" + str(batch) + " objects per call)", "",
            "| H | encoder ms | sampling ms | rank+agg ms | latency median ms | p90 ms | objects/s (1/call) "
            f"| batched ms/object | objects/s ({batch}/call) |",
            "|---|---|---|---|---|---|---|---|---|"]
    lat: dict[int, float] = {}
    thr: dict[int, float] = {}
    for h in (5, 10, 20, 500):
        r = max(2, reps // 5) if h == 500 else reps
        single = run_stage(1, 50, h, n_points, r)
        totals = [sum(s) for s in single]
        med = [statistics.median(s[i] for s in single) for i in range(3)]
        batched = run_stage(batch, 50, h, n_points, max(2, r // 2))
        bt = statistics.median(sum(s) for s in batched)
        lat[h], thr[h] = statistics.median(totals), batch / (bt / 1e3)
        label = f"{h} (GenPose steps, reference)" if h == 500 else str(h)
        out.append(f"| {label} | {med[0]:.1f} | {med[1]:.1f} | {med[2]:.1f} | {lat[h]:.1f} | {p90(totals):.1f} | "
                   f"{1e3 / lat[h]:.1f} | {bt / batch:.2f} | {thr[h]:.1f} |")
    out += ["", "Speed-up against H = 500 with the same network: "
            + ", ".join(f"H = {h}: {lat[500] / lat[h]:.1f}× latency, {thr[h] / thr[500]:.1f}× throughput"
                        for h in (5, 10, 20)), ""]

    # 2. the public API, end to end
    rng = np.random.default_rng(0)
    cloud_np = (rng.normal(size=(2000, 3)) * 0.05 + [0, 0, 0.8]).astype(np.float32)
    api_times = []
    for i in range(reps + 1):
        sync(device)
        t0 = time.perf_counter()
        api.estimate(cloud_np, "mug")
        sync(device)
        if i:
            api_times.append(1e3 * (time.perf_counter() - t0))
    many = [cloud_np] * batch
    t0 = time.perf_counter()
    r_api = max(2, reps // 4)
    for _ in range(r_api):
        api.estimate_batch(many, ["mug"] * batch)
    api_batch = (time.perf_counter() - t0) / r_api
    out += ["### `PoseEstimator` end to end (validation, resampling of a 2000-point cloud, K = 50, H = 20)", "",
            "| call | median ms | p90 ms | objects/s |", "|---|---|---|---|",
            f"| estimate (1 object) | {statistics.median(api_times):.1f} | {p90(api_times):.1f} | "
            f"{1e3 / statistics.median(api_times):.1f} |",
            f"| estimate_batch ({batch} objects) | {1e3 * api_batch:.1f} | | {batch / api_batch:.1f} |", ""]

    # 3. scaling (H = 20)
    ks = (10, 50, 200) if quick else (10, 25, 50, 100, 200)
    ns = (256, 1024, 4096) if quick else (256, 512, 1024, 2048, 4096)
    bs = (1, 8, 64) if quick else (1, 2, 4, 8, 16, 32, 64)
    sr = max(2, reps // 2)
    out += ["### Scaling (H = 20; one object per call unless stated)", "",
            "| varied | value | encoder ms | sampling ms | rank+agg ms | total ms per call | ms per object |",
            "|---|---|---|---|---|---|---|"]
    for name, values in (("K", ks), ("N points", ns), ("objects per call", bs)):
        for v in values:
            k, n, b = (v, n_points, 1) if name == "K" else (50, v, 1) if name == "N points" else (50, n_points, v)
            res = run_stage(b, k, 20, n, sr if b < 32 else max(2, sr // 2))
            med = [statistics.median(s[i] for s in res) for i in range(3)]
            tot = statistics.median(sum(s) for s in res)
            out.append(f"| {name} | {v} | {med[0]:.1f} | {med[1]:.1f} | {med[2]:.1f} | {tot:.1f} | {tot / b:.2f} |")
    out.append("")

    # 4. achieved GFLOP/s against a large matmul
    from torch.utils.flop_counter import FlopCounterMode

    p = clouds(batch, n_points, device)
    with FlopCounterMode(display=False) as fc:
        staged(p, 50, 20, torch.Generator().manual_seed(0))
    flops = fc.get_total_flops()
    res = run_stage(batch, 50, 20, n_points, max(2, reps // 2))
    t_pipe = statistics.median(sum(s) for s in res) / 1e3
    size = 1024 if quick else 2048
    a = torch.randn(size, size, device=device)
    bmat = torch.randn(size, size, device=device)
    mm = []
    for i in range(4 if quick else 10):
        sync(device)
        t0 = time.perf_counter()
        a @ bmat
        sync(device)
        if i:
            mm.append(time.perf_counter() - t0)
    mm_gflops = 2 * size ** 3 / statistics.median(mm) / 1e9
    pipe_gflops = flops / t_pipe / 1e9
    out += ["### Achieved GFLOP/s (K = 50, H = 20, " + str(batch) + " objects per call)", "",
            "| | GFLOP per object | GFLOP/s | share of matmul |", "|---|---|---|---|",
            f"| pipeline (matmul/conv FLOPs) | {flops / batch / 1e9:.3f} | {pipe_gflops:.1f} | "
            f"{100 * pipe_gflops / mm_gflops:.0f}% |",
            f"| {size}×{size} matmul, fp32 | | {mm_gflops:.1f} | 100% |", ""]

    text = "\n".join(out)
    print(text)
    if args.output:
        from rfmpose.fileio import write_text

        write_text(args.output, text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
