"""Result tables in the layout of the paper's tables, as Markdown (readable as plain text too).

One row per method, columns ``IoU25 IoU50 IoU75`` (only when some row has them), then
``5°2cm 5°5cm 10°2cm 10°5cm``; accuracies and APs are stored as fractions and printed as
percentages. Per-category tables have one row per category plus the mean. ``rfmpose eval``
prints these, and the benchmark docs are generated with the same functions.

A row is a mapping from result keys (``5deg2cm``, ``IoU50``, ``rot_err``, ``trans_err``,
``count``) to numbers, as written under ``"mean"`` and ``"per_category"`` in ``metrics.json``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from rfmpose.categories import CATEGORIES

#: Pose accuracy / AP columns of the paper's tables.
POSE_COLUMNS: tuple[str, ...] = ("5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm")
#: 3D IoU AP columns, shown when present.
IOU_COLUMNS: tuple[str, ...] = ("IoU25", "IoU50", "IoU75")
#: Error and count columns of the per-category tables.
ERROR_COLUMNS: tuple[str, ...] = ("rot_err", "trans_err", "count")

_LABELS = {"rot_err": "rot (°)", "trans_err": "trans (cm)", "count": "n"}
_FRACTION = re.compile(r"^(IoU\d+|[\d.]+deg[\d.]+cm)$")


def column_label(key: str) -> str:
    """Header of a result key: ``5deg2cm`` → ``5°2cm``; ``rot_err`` → ``rot (°)``."""
    if key in _LABELS:
        return _LABELS[key]
    return key.replace("deg", "°") if _FRACTION.match(key) else key


def format_value(key: str, value: Any, digits: int = 1) -> str:
    """A cell: fractions (accuracies, APs) as percentages, counts as integers, ``-`` if missing."""
    if value is None:
        return "-"
    try:
        x = float(value)
    except (TypeError, ValueError):
        return str(value)
    if math.isnan(x):
        return "-"
    if key == "count":
        return str(int(x))
    if _FRACTION.match(key):
        return f"{100.0 * x:.{digits}f}"
    return f"{x:.{max(digits, 2)}f}"


def default_columns(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    """IoU columns present in any row, then the four pose columns."""
    rows = list(rows)
    iou = [k for k in IOU_COLUMNS if any(k in r for r in rows)]
    return iou + list(POSE_COLUMNS)


def _markdown(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h)
              for i, h in enumerate(header)]
    def line(cells: Sequence[str]) -> str:
        first = cells[0].ljust(widths[0])
        rest = [c.rjust(w) for c, w in zip(cells[1:], widths[1:])]
        return "| " + " | ".join([first, *rest]) + " |"
    sep = "|" + "|".join(
        [":" + "-" * (widths[0] + 1)] + ["-" * (w + 1) + ":" for w in widths[1:]]
    ) + "|"
    return "\n".join([line(header), sep, *(line(r) for r in body)])


def format_table(
    rows: Mapping[str, Mapping[str, Any]] | Sequence[tuple[str, Mapping[str, Any]]],
    columns: Sequence[str] | None = None,
    first_header: str = "Method",
    title: str | None = None,
    digits: int = 1,
) -> str:
    """The paper's table: one row per method.

    Args:
        rows: ``{method: {key: value}}`` or a sequence of ``(method, {key: value})`` (order kept).
        columns: Result keys to show; default :func:`default_columns`.
        first_header: Header of the first column.
        title: Optional line printed above the table.
        digits: Decimals of the percentages.

    Returns:
        A Markdown table (no trailing newline).
    """
    items = list(rows.items()) if isinstance(rows, Mapping) else list(rows)
    cols = list(columns) if columns is not None else default_columns(r for _, r in items)
    header = [first_header] + [column_label(c) for c in cols]
    body = [[str(name)] + [format_value(c, r.get(c), digits) for c in cols] for name, r in items]
    table = _markdown(header, body)
    return f"{title}\n{table}" if title else table


def format_category_table(
    per_category: Mapping[str, Mapping[str, Any]],
    mean: Mapping[str, Any] | None = None,
    columns: Sequence[str] | None = None,
    title: str | None = None,
    digits: int = 1,
    skip_empty: bool = True,
) -> str:
    """Per-category table: one row per category (NOCS order), then ``mean``.

    Args:
        per_category: ``{category: {key: value}}``.
        mean: The mean row, if any.
        columns: Result keys; default the pose (and present IoU) columns, then the error
            and count columns present.
        title: Optional line above the table.
        digits: Decimals of the percentages.
        skip_empty: Leave out categories whose ``count`` is 0.
    """
    names = [c for c in CATEGORIES if c in per_category]
    names += [c for c in per_category if c not in names]
    items = [(n, per_category[n]) for n in names
             if not (skip_empty and per_category[n].get("count", 1) == 0)]
    if mean is not None:
        items.append(("mean", mean))
    if columns is None:
        columns = default_columns(r for _, r in items)
        columns += [k for k in ERROR_COLUMNS if any(k in r for _, r in items)]
    return format_table(items, columns, first_header="Category", title=title, digits=digits)


def eval_tables(metrics: Mapping[str, Any], method: str) -> str:
    """The tables ``rfmpose eval`` prints, from its ``metrics.json`` content.

    An accuracy row (with the IoU APs when sizes were predicted), the NOCS mAP row, and the
    per-category accuracy table with mean errors.
    """
    acc = metrics["accuracy"]
    parts = []
    main = dict(acc["mean"])
    nocs = metrics.get("map")
    if nocs is not None:
        main.update({k: v for k, v in nocs["mean"].items() if k in IOU_COLUMNS})
    parts.append(format_table([(method, main)], title="Accuracy (%)"))
    if nocs is not None:
        parts.append(format_table([(method, nocs["mean"])], title="NOCS mAP (%)"))
    parts.append(
        format_category_table(acc["per_category"], acc["mean"],
                              title=f"Per category, {method} (accuracy %, mean errors)")
    )
    size = metrics.get("size")
    if size is not None:
        per = ", ".join(f"{k} {100 * v:.1f}" for k, v in size["per_category_rel_err"].items())
        parts.append(f"Mean relative size error (%): {100 * size['mean_rel_err']:.1f} ({per})")
    return "\n\n".join(parts)


def map_curves_figure(map_section: Mapping[str, Any], title: str = "") -> bytes:
    """PNG bytes of the mAP curves of ``metrics.json``'s ``map`` section, as the NOCS code plots
    them: AP against the 3D IoU threshold (when sizes are predicted), against the rotation
    threshold (any translation: the 100 cm sentinel) and against the translation threshold (any
    rotation: the 360° sentinel), per category and their mean."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    grid = map_section["grid"]
    degrees, shifts = np.asarray(grid["degrees"]), np.asarray(grid["shifts_cm"])
    d_curve, s_curve = degrees < 360, shifts < 100
    panels = (["iou"] if "iou_ap" in grid else []) + ["rotation", "translation"]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6))
    present = [c for c in CATEGORIES if map_section.get("num_gt", {}).get(c, 0) > 0]
    for ax, panel in zip(np.atleast_1d(axes), panels):
        curves = [(c, grid["iou_ap" if panel == "iou" else "pose_ap"][c]) for c in present]
        curves.append(("mean", grid["mean_iou_ap" if panel == "iou" else "mean_pose_ap"]))
        for name, ap in curves:
            ap = np.asarray(ap, float)
            if panel == "iou":
                x, y, label = 100 * np.asarray(grid["iou_thresholds"]), ap, "3D IoU (%)"
            elif panel == "rotation":
                x, y, label = degrees[d_curve], ap[d_curve, -1], "rotation error (°)"
            else:
                x, y, label = shifts[s_curve], ap[-1, s_curve], "translation error (cm)"
            style = {"color": "black", "lw": 2.2} if name == "mean" else {"lw": 1.2}
            ax.plot(x, 100 * y, label=name, **style)
        ax.set(xlabel=label, ylabel="AP (%)", ylim=(0, 101), xlim=(x.min(), x.max()))
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="lower left" if "iou" in panels else "lower right")
    fig.suptitle(f"{title} (IoU: {map_section.get('iou_form', 'catre')})" if title else "", fontsize=9)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return buffer.getvalue()
