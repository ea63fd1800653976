"""The summary of a tracking run: FPS (network, data, end to end) and the CAPTRA metrics.

:func:`summarize` turns the lines of ``track.jsonl`` (dicts) and the run's timing into the
content of ``summary.json``; :func:`format_summary` prints it as a table.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import torch

from rfmpose.categories import CATEGORIES
from rfmpose.metrics.tracking import TrackingMetrics


def _rate(count: float, seconds: float) -> float:
    return float(count) / seconds if seconds > 0 else float("nan")


def summarize(records: Iterable[Mapping[str, Any]], timing: Mapping[str, Any]) -> dict[str, Any]:
    """``summary.json`` content of a run.

    Args:
        records: Lines of ``track.jsonl``; those with ``"scored": true`` and errors enter the
            metrics (:class:`~rfmpose.metrics.tracking.TrackingMetrics`).
        timing: ``frames``, ``network_frames`` (frames in which the network ran),
            ``network_s``, ``data_s``, ``wall_s`` (seconds).

    Returns:
        ``{"frames", "lines", "scored", "timing": {..., "fps_network", "fps_data",
        "fps_end_to_end"}, "metrics": {"mean": {rot_err, trans_err, 5deg5cm},
        "per_category": {name: {..., count}}} | None}``: FPS are frames per second (a frame's
        instances run as one batch); ``fps_network`` counts only frames in which the network
        ran; ``metrics`` is None when no line has ground truth. Errors in degrees and cm,
        ``5deg5cm`` as a fraction. With confidences on every scored line (a calibrated
        model): ``confidence``, how well they predict the 5°5cm successes (ECE, AUROC, Brier
        score, mean confidence, success rate).
    """
    records = list(records)
    scored = [r for r in records if r.get("scored") and "rot_err" in r]
    t = dict(timing)
    t["fps_network"] = _rate(t.get("network_frames", 0), float(t.get("network_s", 0.0)))
    t["fps_data"] = _rate(t.get("frames", 0), float(t.get("data_s", 0.0)))
    t["fps_end_to_end"] = _rate(t.get("frames", 0), float(t.get("wall_s", 0.0)))
    metrics = None
    if scored:
        tm = TrackingMetrics()
        tm.update({"rot_err": torch.tensor([r["rot_err"] for r in scored], dtype=torch.float64),
                   "trans_err": torch.tensor([r["trans_err"] for r in scored], dtype=torch.float64)},
                  {"category": torch.tensor([CATEGORIES.index(r["category"]) for r in scored])})
        full = tm.summary()
        metrics = {"mean": full["mean"],
                   "per_category": {k: v for k, v in full["per_category"].items() if v["count"] > 0}}
    out = {"frames": int(t.get("frames", 0)), "lines": len(records), "scored": len(scored),
           "timing": t, "metrics": metrics}
    rated = [r for r in scored if "confidence" in r]
    if rated and len(rated) == len(scored):
        from rfmpose.inference.confidence import calibration_metrics, success_of

        success = success_of([r["rot_err"] for r in rated], [r["trans_err"] for r in rated])
        full = calibration_metrics([r["confidence"] for r in rated], success)
        out["confidence"] = {k: full[k] for k in ("ece", "auroc", "brier", "mean_confidence", "success_rate", "count")}
    return out


def _fmt(value: Any, digits: int = 1, scale: float = 1.0) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{float(value) * scale:.{digits}f}"


def format_summary(summary: Mapping[str, Any], title: str = "tracking") -> str:
    """A plain-text table: FPS, then per category and mean R error (°), t error (cm), 5°5cm (%)."""
    t = summary["timing"]
    lines = [
        f"{title}: {summary['frames']} frames, {summary['lines']} lines, {summary['scored']} scored",
        f"FPS  network {_fmt(t.get('fps_network'))}  data {_fmt(t.get('fps_data'))}  "
        f"end to end {_fmt(t.get('fps_end_to_end'))}  "
        f"(network {_fmt(t.get('network_s'), 2)} s, data {_fmt(t.get('data_s'), 2)} s, "
        f"wall {_fmt(t.get('wall_s'), 2)} s)",
    ]
    c = summary.get("confidence")
    if c:
        lines.append(f"confidence  ECE {c['ece']:.3f}  AUROC {_fmt(c['auroc'], 3)}  mean {c['mean_confidence']:.3f} "
                     f"against {c['success_rate']:.3f} within 5°5cm")
    m = summary.get("metrics")
    if not m:
        lines.append("no ground truth: no errors")
        return "\n".join(lines)
    head = f"| {'category':<10} | {'n':>5} | {'R err (°)':>9} | {'t err (cm)':>10} | {'5°5cm (%)':>9} |"
    lines += [head, "|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|"]
    rows = [(name, v) for name, v in m["per_category"].items()]
    rows.append(("mean", {**m["mean"], "count": sum(v["count"] for _, v in rows)}))
    for name, v in rows:
        lines.append(f"| {name:<10} | {v['count']:>5} | {_fmt(v['rot_err'], 2):>9} | "
                     f"{_fmt(v['trans_err'], 2):>10} | {_fmt(v['5deg5cm'], 1, 100.0):>9} |")
    return "\n".join(lines)
