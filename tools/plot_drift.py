"""Drift of a tracking run: rotation and translation error against the frame index.

    python tools/plot_drift.py RUN/track.jsonl [--out drift.png] [--by instance|category]

Reads the lines of ``rfmpose track`` (``track.jsonl``) and draws two panels (rotation error in
degrees, translation error in cm) with one curve per instance (default) or per category (mean
over its instances per frame), plus the mean over everything per frame as a thick black line.
Lines without errors (``lost`` frames, runs without ground truth) are skipped; initialisation
lines are drawn as points. Writes a PNG (matplotlib, Agg backend) and prints its path.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path


def read_lines(path: str | Path) -> list[dict]:
    """The JSON lines of a ``track.jsonl`` (a truncated last line, from an interrupted run,
    is ignored)."""
    out = []
    for text in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(text))
        except json.JSONDecodeError:
            continue
    return out


def drift_series(lines: list[dict], by: str = "instance") -> dict[str, dict[str, list]]:
    """``{label: {"frame": [...], "rot_err": [...], "trans_err": [...]}}`` sorted by frame,
    averaged per frame within a label (``by``: ``instance`` or ``category``), plus ``"mean"``."""
    groups: dict[str, dict[int, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    for r in lines:
        if "rot_err" not in r or r.get("status") == "lost":
            continue
        label = r["instance"] if by == "instance" else r["category"]
        for name in (label, "mean"):
            groups[name][int(r["frame"])].append((float(r["rot_err"]), float(r["trans_err"])))
    series = {}
    for name, frames in groups.items():
        ks = sorted(frames)
        series[name] = {
            "frame": ks,
            "rot_err": [sum(e[0] for e in frames[k]) / len(frames[k]) for k in ks],
            "trans_err": [sum(e[1] for e in frames[k]) / len(frames[k]) for k in ks],
        }
    return series


def plot(lines: list[dict], out: str | Path, by: str = "instance", title: str | None = None) -> Path:
    """Draw the drift plot of ``lines`` to the PNG ``out``; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = drift_series(lines, by)
    if not series:
        raise ValueError("no line has errors (no ground truth, or every instance lost)")
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for name, s in series.items():
        style = dict(color="black", linewidth=2.5, zorder=3) if name == "mean" else dict(linewidth=1, alpha=0.8)
        axes[0].plot(s["frame"], s["rot_err"], label=name, **style)
        axes[1].plot(s["frame"], s["trans_err"], label=name, **style)
    inits = [r for r in lines if r.get("status") == "init" and "rot_err" in r]
    if inits:
        axes[0].scatter([r["frame"] for r in inits], [r["rot_err"] for r in inits], marker="x", color="red",
                        zorder=4, label="(re)initialisation")
        axes[1].scatter([r["frame"] for r in inits], [r["trans_err"] for r in inits], marker="x", color="red",
                        zorder=4)
    axes[0].axhline(5.0, color="grey", linestyle=":", linewidth=1)
    axes[1].axhline(5.0, color="grey", linestyle=":", linewidth=1)
    axes[0].set_ylabel("rotation error (°)")
    axes[1].set_ylabel("translation error (cm)")
    axes[1].set_xlabel("frame")
    axes[0].set_title(title or "tracking drift")
    axes[0].legend(fontsize=7, ncol=2, loc="upper left")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("track_jsonl", help="track.jsonl of an `rfmpose track` run")
    parser.add_argument("--out", help="output PNG (default: drift.png beside the input)")
    parser.add_argument("--by", choices=("instance", "category"), default="instance")
    parser.add_argument("--title")
    args = parser.parse_args(argv)
    src = Path(args.track_jsonl)
    if not src.is_file():
        print(f"plot_drift: error: {src} is not a file", file=sys.stderr)
        return 2
    try:
        out = plot(read_lines(src), args.out or src.with_name("drift.png"), args.by, args.title)
    except ValueError as exc:
        print(f"plot_drift: error: {src}: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
