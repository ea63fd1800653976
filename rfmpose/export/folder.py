"""An export folder: the graph files and :data:`SETTINGS_FILE`, written all at once or not at all.

The JSON says everything a runtime needs around the graphs (docs/deployment.md has a standalone
numpy + onnxruntime loop that reads nothing else): the pose vector and how it decodes, the
points per cloud, the prior, the time grid and the integrator's step, K, H and ρ, what the critic reads,
each graph's file and its input and output shapes (dynamic axes by name), and the model spec.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from rfmpose.errors import UserError

#: The JSON of an export folder.
SETTINGS_FILE = "rfmpose_export.json"

#: ``format_version`` of :data:`SETTINGS_FILE`.
FORMAT_VERSION = 1

#: Graph file suffix per format.
SUFFIXES = {"onnx": ".onnx", "torchscript": ".pt"}

#: The graphs an export may hold (rfmpose.export.graphs).
GRAPH_NAMES = ("encoder", "velocity", "critic", "scorer")

#: One step of each built-in integrator from ``x`` at ``t_h``, with ``dt = 1 / steps``.
STEPS = {"euler": "x <- x + dt * v(x, t_h)",
         "midpoint": "x <- x + dt * v(x + dt/2 * v(x, t_h), t_h + dt/2)",
         "heun": "v0 = v(x, t_h); x <- x + dt/2 * (v0 + v(x + dt * v0, t_h + dt))"}


def filter_settings(model: Any, spec: Any = None) -> dict[str, Any]:
    """What the model's cloud filter (``spec``; None: the one in the model's spec) does to each
    cloud before the encoder graph runs."""
    from rfmpose.inference.filters import KeepAll, RadialTrim

    flt = model.cloud_filter
    spec = model.spec.get("cloud_filter", "none") if spec is None else spec
    if isinstance(flt, KeepAll):
        return {"spec": spec, "run": "nothing: every point goes to the encoder"}
    if isinstance(flt, RadialTrim):
        return {"spec": spec, "quantile": flt.quantile, "factor": flt.factor, "margin_m": flt.margin_m,
                "run": "before the encoder, per cloud p (N, 3): d_i = |p_i - median(p)| (per-axis median); "
                       "keep p_i where d_i <= factor * quantile(d, quantile) + margin_m; replace the "
                       "dropped points by the kept ones repeated in order, so N stays the same"}
    return {"spec": spec, "run": f"{type(flt).__qualname__}: see that cloud filter's documentation"}


def export_settings(model: Any, fmt: str, shapes: dict[str, Any], info: dict[str, Any],
                    settings: Any = None) -> dict[str, Any]:
    """The content of :data:`SETTINGS_FILE`.

    Args:
        model: The :class:`~rfmpose.models.pose_model.PoseModel`.
        fmt: ``onnx`` or ``torchscript``.
        shapes: ``{graph: {"inputs", "outputs"}}`` (:meth:`rfmpose.export.graphs.Graph.shapes`).
        info: What the checkpoint says of the model (``stage``, ``num_points``, ``path``).
        settings: The :class:`~rfmpose.inference.settings.InferenceSettings` written (or a
            mapping of some of its fields; None: the defaults).
    """
    from rfmpose.inference.settings import InferenceSettings
    from rfmpose.version import __version__

    s = InferenceSettings.of(settings)

    pose = model.pose
    critic = None
    if model.critic is not None:
        critic = {"num_points": int(model.critic.num_points),
                  "time": "t0 + (steps - 1) * (1 - t0) / steps: the start of the last step",
                  "local_points": "R^T (p - t) / (mean distance of the cloud's points to their mean), "
                                  "p = points[:, floor(i * N / num_points)]"}
    scorer = None
    if model.scorer is not None:
        scorer = {"num_points": int(model.scorer.num_points),
                  "candidates": "the final candidates (R, t) of the flow",
                  "local": "R^T (p - t) in metres, p = points[:, floor(i * N / num_points)]",
                  "half": "max(size / 2, 0.001), size from the encoder graph",
                  "ranking": "keep the top ceil(keep_ratio * K) by scores[:, 0] (rotations) and scores[:, 1] "
                             "(translations)"}
    return {
        "format": f"rfmpose-{fmt}", "format_version": FORMAT_VERSION, "rfmpose_version": __version__,
        "source": info.get("path"), "stage": info.get("stage"),
        "num_points": int(info["num_points"]),
        "graphs": {name: {"file": name + SUFFIXES[fmt], **shape} for name, shape in shapes.items()},
        "pose": {"spec": model.spec["pose"], "dim": int(pose.dim), "rot_dim": int(pose.rot_dim),
                 "translation_scale": float(pose.translation_scale),
                 "translation": "t = x[rot_dim:] * translation_scale + mean(points)"},
        "sampling": {"num_candidates": s.num_candidates, "steps": s.steps, "keep_ratio": s.keep_ratio,
                     "ranker": s.ranker, "aggregator": s.aggregator, "integrator": model.spec["integrator"],
                     "prior": "x_0 ~ N(0, I), shape (batch, num_candidates, dim)",
                     "time_grid": "t_h = h / steps for h = 0 .. steps - 1, passed as t of shape (1, 1)",
                     "step": STEPS.get(_integrator_name(model.spec["integrator"]),
                                       "see the integrator's step in rfmpose.sampling.integrators"),
                     "refine": {**s.refine.as_dict(),
                                "pass": "x_start = start * x_estimate + (1 - start) * x_0 (x_estimate: the current "
                                        "estimate encoded as a pose vector), integrated over t_h = start + h * "
                                        "(1 - start) / steps, then ranked and aggregated again"}},
        "critic": critic,
        "scorer": scorer,
        "cloud_filter": filter_settings(model, s.cloud_filter),
        "model": model.spec,
    }


def _integrator_name(spec: Any) -> str:
    return str(spec.get("name") if isinstance(spec, dict) else spec)


def read_settings(folder: str | Path, fmt: str) -> dict[str, Any]:
    """The checked :data:`SETTINGS_FILE` of an export folder of format ``fmt``.

    Raises:
        UserError: No folder, no or unreadable JSON, another format or version, a missing graph.
    """
    folder = Path(folder)
    path = folder / SETTINGS_FILE
    if not folder.is_dir():
        raise UserError(f"export {folder} is not a folder; expected the output of `rfmpose export CKPT`")
    try:
        settings = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise UserError(f"{path} cannot be read ({type(exc).__name__}); expected the settings file of "
                        "`rfmpose export CKPT`") from None
    if not isinstance(settings, dict) or settings.get("format") != f"rfmpose-{fmt}":
        raise UserError(f"{path} is not an rfmpose {fmt} export (format 'rfmpose-{fmt}' expected)")
    if settings.get("format_version") != FORMAT_VERSION:
        raise UserError(f"{path}: format_version {settings.get('format_version')!r}; this rfmpose reads "
                        f"{FORMAT_VERSION}: export the checkpoint again")
    for name, graph in settings.get("graphs", {}).items():
        if not (folder / graph["file"]).is_file():
            raise UserError(f"{path}: the {name} graph {folder / graph['file']} is missing")
    return settings


def check_output(folder: Path) -> None:
    """Refuse an output that is a file, or a non-empty folder that is not an earlier export.

    Raises:
        UserError: Naming the path and what was expected.
    """
    if folder.exists() and not folder.is_dir():
        raise UserError(f"--output {folder} is a file; expected a folder (new, or an earlier export)")
    if folder.is_dir() and any(folder.iterdir()) and not (folder / SETTINGS_FILE).is_file():
        raise UserError(f"--output {folder} is a folder with other files in it; expected a new folder or "
                        "an earlier export (which is replaced)")
    if folder.is_dir() and (folder / SETTINGS_FILE).is_file():
        own = {SETTINGS_FILE} | {f"{graph}{suffix}" for graph in GRAPH_NAMES for suffix in SUFFIXES.values()}
        others = sorted(p.name for p in folder.iterdir() if p.name not in own)
        if others:
            raise UserError(f"--output {folder} is an earlier export with other files in it ({', '.join(others[:3])}"
                            f"{', ...' if len(others) > 3 else ''}), which replacing it would delete; move them "
                            "or export elsewhere")
    parent = folder.parent if folder.parent != Path("") else Path(".")
    existing = parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not os.access(existing, os.W_OK):
        raise UserError(f"--output {folder}: cannot create it under {existing} (not a writable folder)")


def write_folder(folder: Path, files: dict[str, bytes], settings: dict[str, Any]) -> None:
    """Write ``files`` and the settings JSON as ``folder``, replacing an earlier export whole.

    Everything is written into a hidden sibling first and renamed into place, so an interrupted
    export leaves the old folder (or none), never half of one.

    Raises:
        UserError: An output that is not an export folder, or a write that failed (a full disk),
            with the earlier export left as it was.
    """
    from rfmpose.fileio import remove_stale_staging, staging_folder

    check_output(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(folder)  # what killed exports left
    staging = staging_folder(folder, "partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        for name, data in files.items():
            (staging / name).write_bytes(data)
        (staging / SETTINGS_FILE).write_text(json.dumps(settings, indent=2) + "\n", encoding="utf-8")
        os.chmod(staging, 0o755)
        if folder.exists():
            old = staging_folder(folder, "old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(folder, old)
            os.replace(staging, folder)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging, folder)
    except OSError as exc:  # a full disk, a folder made read-only meanwhile: nothing was replaced
        raise UserError(f"--output {folder}: cannot write the export ({exc.strerror or exc}); "
                        f"{'the earlier export was left as it was' if folder.exists() else 'nothing was written'}") from None
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
