"""Inference speed of RFM-Pose per backend: ms/object, objects/s, tracking FPS, share of matmul peak.

Usage::

    python tools/bench_speed.py                          # the bundled model, every backend, CPU
    python tools/bench_speed.py --quick                  # few repeats: checks the script works
    python tools/bench_speed.py --backends torch,onnx --seq data_cache/synth/default/seq/scene_1
    python tools/bench_speed.py --device cuda --precisions fp32,bf16,fp16 --output gpu.md

Everything is measured in one run on one machine and printed as Markdown (``--output`` also
writes it to a file). The backends (:mod:`rfmpose.inference.backends`) are timed *interleaved*
(each repetition runs every backend once, in rotating order), so a disturbance of a shared
machine falls on all of them alike: read the ratios. The run prints:

1. the machine (CPU, cores, threads, device) and its load average (``os.getloadavg``) at the
   start and the end;
2. each backend's deviation from the torch backend on the same clouds and prior draws (a float32
   backend off by more than 1e-4 is not timed);
3. for H = 5, 10, 20 and K = 50: ms/object and objects/s at one object per call (median, p90) and
   at ``--batch`` objects per call, and the speed-up over the torch backend, for the model's
   pipeline (encoder, sampling, ranking and aggregation);
4. per backend, at ``--batch`` objects per call: the encoder alone, and the pipeline with the
   refinement passes against without them (``Refinement(passes=0)``), interleaved;
5. the :class:`rfmpose.PoseEstimator` call end to end (validation, resampling of a 2000-point cloud);
6. with ``--seq`` (default: the default world's ``seq/scene_1`` when it exists), tracking FPS
   end to end over ``--track-frames`` frames, data loading included;
7. each backend's matmul FLOPs per object (``torch.utils.flop_counter``; the onnx graphs compute
   what ``fused`` does) and its achieved GFLOP/s against a 2048×2048 fp32 matmul measured in the
   same run (before and after the timings).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from rfmpose.inference.refinement import Refinement
from rfmpose.inference.settings import InferenceSettings

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

HS = (5, 10, 20)
K = InferenceSettings().num_candidates  # the default K
#: Deviation from the torch backend above which a float32 backend is not timed.
FP32_TOLERANCE = 1e-4


# -- machine ---------------------------------------------------------------------------------
def machine_rows(device: str) -> list[tuple[str, str]]:
    """Rows of the machine table."""
    from rfmpose.machine import cpu_model

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        usable = os.cpu_count()
    rows = [("CPU", cpu_model()), ("cores", f"{os.cpu_count()} logical, {usable} usable by this process"),
            ("torch", f"{torch.__version__}, {torch.get_num_threads()} threads"), ("device", device)]
    if device.startswith("cuda"):
        rows.append(("GPU", torch.cuda.get_device_name(device)))
    try:
        import onnxruntime

        rows.append(("onnxruntime", onnxruntime.__version__))
    except ImportError:
        rows.append(("onnxruntime", "not installed (no onnx backend)"))
    return rows


def load() -> str:
    """The load average over 1, 5 and 15 minutes."""
    return " / ".join(f"{x:.2f}" for x in os.getloadavg())


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_gflops(device: torch.device, size: int, repeats: int) -> float:
    """GFLOP/s of a ``size``×``size`` fp32 matmul (median)."""
    a, b = torch.randn(size, size, device=device), torch.randn(size, size, device=device)
    times = []
    for i in range(repeats + 1):
        sync(device)
        t0 = time.perf_counter()
        a @ b
        sync(device)
        if i:
            times.append(time.perf_counter() - t0)
    return 2 * size ** 3 / statistics.median(times) / 1e9


# -- model and backends ----------------------------------------------------------------------
def build_untrained(stage: str, device: str) -> tuple[Any, int]:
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


def build_backends(model: Any, names: list[str], precisions: list[str], n_points: int) -> dict[str, Any]:
    """``{label: runner}``: every backend in float32, and the torch backends in each half precision."""
    from rfmpose.inference.backends import make_networks

    runners = {}
    for precision in precisions:
        for name in names:
            if precision != "fp32" and name == "onnx":
                continue
            label = name if precision == "fp32" else f"{name} {precision}"
            t0 = time.perf_counter()
            runners[label] = make_networks(model, name, precision, num_points=n_points)
            print(f"[bench] {label}: built in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return runners


def clouds(b: int, n: int, device: torch.device, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, n, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 0.8])).to(device)


class Pipeline:
    """The model's ``estimate`` (encoder, sampling, ranking, aggregation) with a given runner and
    the estimator's settings (``refine`` replaced when given)."""

    def __init__(self, model: Any, settings: InferenceSettings, refine: Any = None) -> None:
        self.model = model
        self.settings = settings if refine is None else settings.replace(refine=refine)

    def __call__(self, networks: Any, points: torch.Tensor, h: int, seed: int = 0) -> dict[str, torch.Tensor]:
        return self.model.estimate({"points": points}, self.settings.replace(num_candidates=K, steps=h),
                                   generator=torch.Generator().manual_seed(seed), networks=networks)


def deviations(pipe: Pipeline, runners: dict[str, Any], points: torch.Tensor) -> dict[str, tuple[float, float]]:
    """Largest rotation-entry and translation (m) deviation of each runner from ``torch``."""
    ref = pipe(runners["torch"], points, 20)
    out = {}
    for label, nets in runners.items():
        got = pipe(nets, points, 20)
        out[label] = (float((got["R"] - ref["R"]).abs().max()), float((got["t"] - ref["t"]).abs().max()))
    return out


def interleaved(fns: dict[str, Callable[[], Any]], repeats: int, device: torch.device) -> dict[str, list[float]]:
    """Seconds per call of each function: one warm-up each, then ``repeats`` rounds that run
    every function once, the order rotating from round to round."""
    for fn in fns.values():
        fn()
    names, times = list(fns), {name: [] for name in fns}
    for r in range(repeats):
        for name in names[r % len(names):] + names[:r % len(names)]:
            sync(device)
            t0 = time.perf_counter()
            fns[name]()
            sync(device)
            times[name].append(time.perf_counter() - t0)
    return times


def p90(xs: list[float]) -> float:
    return float(np.percentile(xs, 90))


# -- sections --------------------------------------------------------------------------------
def latency_section(pipe: Pipeline, runners: dict[str, Any], n_points: int, batch: int, reps: int,
                    device: torch.device) -> tuple[list[str], dict[tuple[str, int], float]]:
    """The H × backend table; returns its lines and the batched seconds per object."""
    one, many = clouds(1, n_points, device, 1), clouds(batch, n_points, device, 2)
    lines = [f"### Latency (1 object per call) and throughput ({batch} per call), K = {K}", "",
             "| H | backend | ms/object (1/call) median | p90 | objects/s (1/call) | ms/object "
             f"({batch}/call) | objects/s ({batch}/call) | speed-up over torch (1 / {batch} per call) |",
             "|---|---|---|---|---|---|---|---|"]
    per_object: dict[tuple[str, int], float] = {}
    for h in HS:
        single = interleaved({k: (lambda n=n: pipe(n, one, h)) for k, n in runners.items()}, reps, device)
        batched = interleaved({k: (lambda n=n: pipe(n, many, h)) for k, n in runners.items()},
                              max(2, reps // 3), device)
        ref_single, ref_batched = statistics.median(single["torch"]), statistics.median(batched["torch"])
        for label in runners:
            s, b = statistics.median(single[label]), statistics.median(batched[label])
            per_object[(label, h)] = b / batch
            lines.append(f"| {h} | {label} | {1e3 * s:.1f} | {1e3 * p90(single[label]):.1f} | {1 / s:.1f} | "
                         f"{1e3 * b / batch:.2f} | {batch / b:.1f} | {ref_single / s:.2f}× / {ref_batched / b:.2f}× |")
    return lines + [""], per_object


def components_section(model: Any, runners: dict[str, Any], api: Any, n_points: int, batch: int, reps: int,
                       device: torch.device) -> list[str]:
    """Two parts of the batched pipeline per backend, interleaved: the encoder alone, and the
    pipeline with the refinement passes against without them (H = 20)."""
    many = clouds(batch, n_points, device, 2)
    rounds = max(4, reps // 2)  # four pipelines per backend pair: more rounds than the H table's
    encode = interleaved({k: (lambda n=n: n.encode(many)) for k, n in runners.items()}, rounds, device)
    with_pass = Pipeline(model, api.settings)
    without = Pipeline(model, api.settings, Refinement(passes=0))
    fns = {f"{k} {name}": (lambda n=n, p=p: p(n, many, 20)) for k, n in runners.items()
           for name, p in (("with", with_pass), ("without", without))}
    timed = interleaved(fns, rounds, device)
    lines = [f"### Parts of the pipeline ({batch} per call, K = {K}, H = 20)", "",
             f"| backend | `encode` ms/object (encoder, size head) | objects/s with {api.settings.refine.passes} refinement pass(es) | "
             "objects/s without | time ratio |", "|---|---|---|---|---|"]
    for k in runners:
        e, w, wo = (statistics.median(x) for x in (encode[k], timed[f"{k} with"], timed[f"{k} without"]))
        lines.append(f"| {k} | {1e3 * e / batch:.2f} | {batch / w:.1f} | {batch / wo:.1f} | {w / wo:.2f} |")
    return lines + [""]


def api_section(model: Any, runners: dict[str, Any], api: Any, batch: int, reps: int,
                device: torch.device) -> list[str]:
    """``PoseEstimator.estimate`` and ``estimate_batch`` per backend, end to end."""
    rng = np.random.default_rng(0)
    cloud = (rng.normal(size=(2000, 3)) * 0.05 + [0, 0, 0.8]).astype(np.float32)
    estimators = {}
    for label, nets in runners.items():
        est = type(api)(model, api.settings, device=device, seed=api.seed,
                        info={"stage": api.stage, "path": api.source, "num_points": api.num_points})
        est.networks = nets
        estimators[label] = est
    single = interleaved({k: (lambda e=e: e.estimate(cloud, "mug")) for k, e in estimators.items()}, reps, device)
    many = interleaved({k: (lambda e=e: e.estimate_batch([cloud] * batch, "mug")) for k, e in estimators.items()},
                       max(2, reps // 4), device)
    lines = ["### `PoseEstimator` end to end (validation, resampling of a 2000-point cloud, K = 50, H = 20)", "",
             f"| backend | estimate ms median | p90 | objects/s | estimate_batch ({batch}) objects/s |",
             "|---|---|---|---|---|"]
    for label in runners:
        s = statistics.median(single[label])
        lines.append(f"| {label} | {1e3 * s:.1f} | {1e3 * p90(single[label]):.1f} | {1 / s:.1f} | "
                     f"{batch / statistics.median(many[label]):.1f} |")
    return lines + [""]


def tracking_section(model: Any, runners: dict[str, Any], seq: Path, frames: int, n_points: int) -> list[str]:
    """Tracking FPS end to end (data loading included) per backend over the first ``frames`` frames."""
    from rfmpose.data.sequences import FrameSource
    from rfmpose.tracking import TrackSettings, track_sequence

    source = FrameSource(seq, num_points=n_points)
    subset = _FirstFrames(source, frames)
    per_frame = len(source[0].samples)
    d = TrackSettings()
    lines = [f"### Tracking `{seq}` ({frames} frames, {per_frame} objects in the first; K = {d.num_candidates}, "
             f"H' = {d.steps}, t0 = {d.start_time})",
             "", "| backend | FPS end to end | FPS network | FPS data |", "|---|---|---|---|"]
    for label, nets in runners.items():
        with tempfile.TemporaryDirectory() as run_dir:
            callback = track_sequence(model, subset, run_dir, TrackSettings(), networks=nets,
                                      device=str(model.device))
        t = callback.summary["timing"]
        lines.append(f"| {label} | {t['fps_end_to_end']:.1f} | {t['fps_network']:.1f} | {t['fps_data']:.1f} |")
    return lines + [""]


class _FirstFrames:
    """The first ``n`` frames of a frame source."""

    def __init__(self, source: Any, n: int) -> None:
        self.source, self.n = source, min(int(n), len(source))

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> Any:
        if i >= self.n:
            raise IndexError(i)
        return self.source[i]


def flops_section(pipe: Pipeline, runners: dict[str, Any], per_object: dict[tuple[str, int], float],
                  n_points: int, peaks: list[float]) -> list[str]:
    """GFLOP per object and the share of the matmul peak of each backend at H = 20."""
    from torch.utils.flop_counter import FlopCounterMode

    # compiled and onnx run fused's graph, a half precision its base's: count torch and fused only
    points = clouds(4, n_points, pipe.model.device)
    from rfmpose.models.networks import FusedNetworks

    counts = {}
    for label in ("torch", "fused"):
        nets = runners.get(label) or FusedNetworks(pipe.model)
        with FlopCounterMode(display=False) as fc:
            pipe(nets, points, 20)
        counts[label] = fc.get_total_flops() / 4
    peak = statistics.mean(peaks)
    lines = ["### Achieved GFLOP/s (K = 50, H = 20, batched)", "",
             f"Matmul peak: {' and '.join(f'{p:.1f}' for p in peaks)} GFLOP/s (2048×2048 fp32, before and after "
             f"the timings; mean {peak:.1f}).", "",
             "| backend | GFLOP per object | GFLOP/s | share of matmul peak |", "|---|---|---|---|"]
    for label in runners:
        flops = counts.get("torch" if label.split()[0] == "torch" else "fused")
        if flops is None:
            continue
        rate = flops / per_object[(label, 20)] / 1e9
        lines.append(f"| {label} | {flops / 1e9:.3f} | {rate:.1f} | {100 * rate / peak:.0f}% |")
    return lines + [""]


# -- main ------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    from rfmpose.inference.backends import BACKENDS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", help="checkpoint (default: the bundled model)")
    ap.add_argument("--untrained", action="store_true", help="an untrained model of the default config")
    ap.add_argument("--stage", choices=("fm", "ppo"), default="ppo", help="stage of --untrained (ppo: with critic)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    ap.add_argument("--backends", default=",".join(BACKENDS), help=f"comma-separated (default: {','.join(BACKENDS)})")
    ap.add_argument("--precisions", default="fp32", help="comma-separated fp32,bf16,fp16 (half: torch backends)")
    ap.add_argument("--quick", action="store_true", help="few repeats: checks the script works")
    ap.add_argument("--batch", type=int, help="objects per call of the throughput rows (default 32; quick 8)")
    ap.add_argument("--repeats", type=int, help="timed rounds per setting (default 12; quick 2)")
    ap.add_argument("--seq", help="sequence folder for the tracking rows (default: the default world's scene_1; "
                                  "none: no tracking rows)")
    ap.add_argument("--track-frames", type=int, default=60, help="frames of the tracking rows (default 60)")
    passes = InferenceSettings().refine.passes
    ap.add_argument("--refine", type=int, default=passes,
                    help=f"refinement passes (default {passes}; docs/concepts.md#refinement-passes)")
    ap.add_argument("--output", help="also write the Markdown to this file")
    return ap.parse_args(argv)


def load_model(args: argparse.Namespace) -> tuple[Any, Any, str]:
    """``(model, PoseEstimator, source)`` of the arguments."""
    from rfmpose.api import PoseEstimator

    if args.untrained:
        model, n_points = build_untrained(args.stage, args.device)
        api = PoseEstimator(model, {"num_points": n_points, "refine": args.refine}, device=args.device,
                            info={"stage": args.stage, "path": "untrained"})
        return model, api, f"untrained default config (stage {args.stage})"
    api = PoseEstimator.from_checkpoint(args.ckpt, {"refine": args.refine}, device=args.device)
    return api.model, api, api.source


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    reps, batch = args.repeats or (2 if args.quick else 12), args.batch or (8 if args.quick else 32)
    device = torch.device(args.device)
    from rfmpose.errors import UserError

    load_start = load()
    try:
        model, api, source = load_model(args)
        runners = build_backends(model, ["torch"] + [b for b in args.backends.split(",") if b and b != "torch"],
                                 [p for p in args.precisions.split(",") if p], api.num_points)
    except UserError as exc:
        print(f"bench_speed: error: {exc}", file=sys.stderr)
        return 2
    n_points = api.num_points
    peaks = [matmul_gflops(device, 1024 if args.quick else 2048, 4 if args.quick else 10)]
    pipe = Pipeline(model, api.settings)
    dev = deviations(pipe, runners, clouds(3, n_points, device, 3))
    out = ["## Inference speed per backend (`tools/bench_speed.py" + (" --quick" if args.quick else "") + "`)", "",
           "| machine | |", "|---|---|", *[f"| {k} | {v} |" for k, v in machine_rows(args.device)],
           f"| model | {source}; {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters; N = {n_points} |",
           f"| timing | interleaved rounds, median over {reps} (1 object per call) and {max(2, reps // 3)} "
           f"({batch} per call) after a warm-up; ρ = {api.keep_ratio}; ranker {type(api.ranker).__name__}; "
           f"refinement passes {api.settings.refine.passes} (start {api.settings.refine.start}, {api.settings.refine.steps} steps) |",
           f"| load average (1/5/15 min) at the start | {load_start} |", "",
           "Deviation from the torch backend (same clouds and prior draws, H = 20; largest rotation-matrix "
           "entry / translation in m): " + ", ".join(f"{k} {r:.1e} / {t:.1e}" for k, (r, t) in dev.items()), ""]
    for label, (r, t) in list(dev.items()):
        if not label.endswith(("bf16", "fp16")) and max(r, t) > FP32_TOLERANCE:
            print(f"bench_speed: {label} deviates from torch by {max(r, t):.2g}; not timed", file=sys.stderr)
            del runners[label]
    lines, per_object = latency_section(pipe, runners, n_points, batch, reps, device)
    out += lines + components_section(model, runners, api, n_points, batch, reps, device)
    out += api_section(model, runners, api, batch, reps, device)
    seq = Path(args.seq) if args.seq else Path("data_cache/synth/default/seq/scene_1")
    if seq.is_dir():
        out += tracking_section(model, runners, seq, 10 if args.quick else args.track_frames, n_points)
    else:
        out += [f"(No tracking rows: {seq} is not a sequence folder; pass --seq.)", ""]
    peaks.append(matmul_gflops(device, 1024 if args.quick else 2048, 4 if args.quick else 10))
    out += flops_section(pipe, runners, per_object, n_points, peaks)
    out += [f"Load average (1/5/15 min) at the end: {load()}.", ""]
    text = "\n".join(out)
    print(text)
    if args.output:
        from rfmpose.fileio import write_text

        write_text(args.output, text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
