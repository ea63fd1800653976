"""Forward (and optionally forward+backward) time per object of the registered encoders.

Usage::

    python tools/bench_encoder.py                      # pointnet and pointnet2, a few B and N
    python tools/bench_encoder.py --batch 1 8 32 --points 512 1024 --backward
    python tools/bench_encoder.py --encoder pointnet2 --chunk 4 8 16 --device cuda

Prints the machine, torch version and thread count first, then one line per setting with the
median over ``--repeats`` timed runs after one warm-up.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from rfmpose import registry


def _machine(device: str) -> str:
    from rfmpose.machine import describe

    return describe(device)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


def bench(model: torch.nn.Module, batch: int, points: int, device: str, repeats: int,
          backward: bool) -> float:
    """Median milliseconds per object."""
    x = (torch.rand(batch, points, 3, device=device) - 0.5) * 0.2 + 0.5
    times = []
    for i in range(repeats + 1):
        _sync(device)
        start = time.perf_counter()
        if backward:
            model.zero_grad(set_to_none=True)
            model(x).sum().backward()
        else:
            with torch.no_grad():
                model(x)
        _sync(device)
        if i:  # the first run warms up
            times.append(time.perf_counter() - start)
    return statistics.median(times) * 1000.0 / batch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--encoder", nargs="+", default=["pointnet", "pointnet2"])
    parser.add_argument("--batch", nargs="+", type=int, default=[1, 8, 32])
    parser.add_argument("--points", nargs="+", type=int, default=[512, 1024])
    parser.add_argument("--chunk", nargs="+", default=["default"],
                        help="pointnet2 chunk_size values to try ('none' = whole batch)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--backward", action="store_true", help="time forward + backward too")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(_machine(args.device))
    for name in args.encoder:
        chunks = args.chunk if name == "pointnet2" else ["default"]
        for chunk in chunks:
            spec: dict = {"name": name}
            if chunk != "default":
                spec["chunk_size"] = None if chunk.lower() == "none" else int(chunk)
            model = registry.build("encoder", spec).to(args.device)
            params = sum(p.numel() for p in model.parameters())
            label = name if chunk == "default" else f"{name}(chunk={chunk})"
            for n in args.points:
                for b in args.batch:
                    fwd = bench(model, b, n, args.device, args.repeats, backward=False)
                    line = f"{label:<22} params {params / 1e6:5.2f}M  N={n:<5} B={b:<4} forward {fwd:8.2f} ms/object"
                    if args.backward:
                        both = bench(model, b, n, args.device, args.repeats, backward=True)
                        line += f"  fwd+bwd {both:8.2f} ms/object"
                    print(line, flush=True)


if __name__ == "__main__":
    main()
