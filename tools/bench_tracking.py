"""Tracking speed and accuracy of ``rfmpose track`` settings, measured side by side in one run.

Usage::

    python tools/bench_tracking.py                                  # the default and the cheaper settings
    python tools/bench_tracking.py --seq data_cache/synth/default/seq/scene_2 --repeats 5
    python tools/bench_tracking.py --setting "default=" --setting "k6=track.num_candidates=6"

Each ``--setting NAME=OVERRIDES`` (space-separated ``key=value`` overrides of ``rfmpose track``;
empty: the defaults) runs the real ``rfmpose track --seq SEQ ckpt=CKPT seed=R`` in this
process, ``--repeats`` times with seeds 0, 1, ...; each repetition runs every setting once, in
rotating order, so a disturbance of a shared machine falls on all of them alike: read the
ratios. The run prints the machine and its load average at the start and the end, then per
setting the accuracy at 5°5cm (mean ± half the range over the seeds) and the frame rates of
``summary.json``: end to end (the wall time of the tracking loop: reading the frames, the
networks, the records), the networks alone and the data alone (median and range over the
repetitions). Everything is printed as Markdown (``--output`` also writes it to a file).
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

#: The settings compared by default: the defaults and the cheaper settings of docs/tracking.md,
#: "Frame rate" (with a worker process reading the frames).
DEFAULT_SETTINGS = ("default=", "points256=track.num_points=256 track.workers=1",
                    "fast=track.num_points=256 track.num_candidates=6 track.steps=3 track.workers=1")


def parse_setting(text: str) -> tuple[str, list[str]]:
    """``NAME=OVERRIDES`` → ``(NAME, [override, ...])``."""
    name, sep, overrides = text.partition("=")
    if not sep or not re.fullmatch(r"[A-Za-z0-9_-]+", name):
        raise SystemExit(f"--setting {text!r}: expected NAME=OVERRIDES (overrides may be empty)")
    return name, overrides.split()


def run_track(seq: str, ckpt: str, seed: int, overrides: list[str], threads: int | None) -> dict[str, Any]:
    """``summary.json`` of one ``rfmpose track`` run (in a temporary run folder)."""
    from rfmpose.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        args = ["track", "--seq", seq, f"ckpt={ckpt}", f"seed={seed}", f"run_dir={run_dir}", *overrides]
        if threads:
            args.append(f"torch_threads={threads}")
        code = main(args)
        if code != 0:
            raise SystemExit(f"rfmpose {' '.join(args)} exited with {code}")
        return json.loads((run_dir / "summary.json").read_text())


def _spread(values: list[float]) -> str:
    return f"{statistics.median(values):.1f} ({min(values):.1f}–{max(values):.1f})"


def table(results: dict[str, list[dict[str, Any]]], settings: dict[str, list[str]]) -> list[str]:
    """The Markdown table of the runs."""
    lines = ["| setting | overrides | 5°5cm (%) | FPS end to end | FPS network | FPS data |",
             "|---|---|--:|--:|--:|--:|"]
    for name, runs in results.items():
        acc = [100.0 * r["metrics"]["mean"]["5deg5cm"] for r in runs if r.get("metrics")]
        acc_text = (f"{statistics.mean(acc):.1f} ± {(max(acc) - min(acc)) / 2:.1f}" if acc else "(no labels)")
        fps = {key: [r["timing"][key] for r in runs] for key in ("fps_end_to_end", "fps_network", "fps_data")}
        lines.append(f"| {name} | `{' '.join(settings[name]) or '(defaults)'}` | {acc_text} | "
                     f"{_spread(fps['fps_end_to_end'])} | {_spread(fps['fps_network'])} | {_spread(fps['fps_data'])} |")
    return lines


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seq", default="data_cache/synth/default/seq/scene_1", help="sequence folder")
    ap.add_argument("--ckpt", default="bundled", help="checkpoint or model name (default: bundled)")
    ap.add_argument("--setting", action="append", help="NAME=OVERRIDES, repeatable (default: the default "
                    "and the cheaper settings of docs/tracking.md)")
    ap.add_argument("--repeats", type=int, default=3, help="repetitions, seeds 0.. (default 3)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: rfmpose's)")
    ap.add_argument("--output", help="also write the Markdown here")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark (see the module docstring); returns 0."""
    import torch

    args = parse_args(argv)
    threads = torch.get_num_threads()
    try:
        if args.threads:
            torch.set_num_threads(args.threads)  # the runs' (torch_threads): the machine table says so
        return _run(args)
    finally:
        torch.set_num_threads(threads)


def _run(args: argparse.Namespace) -> int:
    from bench_speed import load, machine_rows

    if not Path(args.seq).is_dir():
        raise SystemExit(f"--seq {args.seq}: not a folder (make the default world with `rfmpose data synth`)")
    settings = dict(parse_setting(s) for s in (args.setting or DEFAULT_SETTINGS))
    names = list(settings)
    load_start = load()
    results: dict[str, list[dict[str, Any]]] = {name: [] for name in names}
    for r in range(args.repeats):
        for name in names[r % len(names):] + names[:r % len(names)]:
            results[name].append(run_track(args.seq, args.ckpt, r, settings[name], args.threads))
    first = next(iter(results.values()))[0]
    out = ["# Tracking speed", "", "| | |", "|---|---|", *(f"| {k} | {v} |" for k, v in machine_rows("cpu")),
           f"| load average at start / end | {load_start} → {load()} |", "",
           f"`{args.seq}`: {first['frames']} frames, {first['lines'] // max(1, first['frames'])} instances per "
           f"frame, `{args.ckpt}`, {args.repeats} repetitions (seeds 0–{args.repeats - 1}), interleaved.", "",
           *table(results, settings), ""]
    text = "\n".join(out)
    print(text)
    if args.output:
        Path(args.output).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
