"""``rfmpose export [CKPT] --format onnx|torchscript [--output DIR]``: the networks as graphs.

Writes DIR (default ``./<checkpoint name>-<format>``) with one graph per network (``encoder``,
``velocity``, and ``critic`` for a stage-2 model; dynamic batch and candidate axes) and
``rfmpose_export.json``, the settings that run them (:func:`rfmpose.export.folder.export_settings`;
docs/deployment.md runs them with onnxruntime and numpy alone). Before anything is written, the
exported graphs are run on a test cloud and must give the torch model's poses (within 1e-3 in
every rotation entry, 1e-4 m); an earlier export at DIR is replaced whole, or left as it was.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rfmpose.errors import UserError
from rfmpose.inference.settings import InferenceSettings

FORMATS = ("onnx", "torchscript")

#: Largest deviation of an export's poses from the torch model's that the check accepts.
ROTATION_TOLERANCE, TRANSLATION_TOLERANCE_M = 1e-3, 1e-4


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``rfmpose export``."""
    parser.add_argument("ckpt", nargs="?", metavar="CKPT", help="checkpoint (default: the bundled model)")
    parser.add_argument("--format", choices=FORMATS, default="onnx", help="graph format (default: onnx)")
    parser.add_argument("--output", metavar="DIR", help="output folder (default: ./<checkpoint name>-<format>)")
    d = InferenceSettings()
    parser.add_argument("--num-candidates", type=int, help=f"K written to the settings (default {d.num_candidates})")
    parser.add_argument("--steps", type=int, help=f"H written to the settings (default {d.steps})")
    parser.add_argument("--keep-ratio", type=float, help=f"ρ written to the settings (default {d.keep_ratio})")
    parser.add_argument("--verbose", action="store_true", help="full stack traces on errors")


def _check_runs(model: Any, graphs: dict[str, bytes], fmt: str, names: list[str], num_points: int) -> float:
    """Run the exported graphs through the model's sampler on a test cloud; returns the largest
    rotation deviation from the torch networks.

    Raises:
        UserError: A deviation above the tolerances.
    """
    import torch

    from rfmpose.models.networks import TorchNetworks

    if fmt == "onnx":
        from rfmpose.export.onnx import OnnxNetworks

        networks = OnnxNetworks(graphs, names)
    else:
        from rfmpose.export.torchscript import TorchScriptNetworks

        networks = TorchScriptNetworks(graphs, names)
    points = torch.randn(2, num_points, 3, generator=torch.Generator().manual_seed(0)) * 0.05
    points = points + torch.tensor([0.0, 0.0, 0.8])
    check = InferenceSettings(num_candidates=8, steps=4, cloud_filter=None)
    outs = [model.estimate({"points": points}, check, networks=n, generator=torch.Generator().manual_seed(0))
            for n in (TorchNetworks(model), networks)]
    rot = float((outs[0]["R"] - outs[1]["R"]).abs().max())
    trans = float((outs[0]["t"] - outs[1]["t"]).abs().max())
    if not (rot <= ROTATION_TOLERANCE and trans <= TRANSLATION_TOLERANCE_M):
        raise UserError(f"the {fmt} graphs do not reproduce the model (rotation entries off by {rot:.2g}, "
                        f"translations by {trans:.2g} m); nothing was written")
    return rot


def export_checkpoint(ckpt: str | None, fmt: str, output: str | None, settings: Any = None) -> Path:
    """Export ``ckpt`` (None: the bundled model) as ``fmt`` graphs into ``output``, with the
    inference ``settings`` (:class:`~rfmpose.inference.settings.InferenceSettings` or a mapping
    of its fields; None: the defaults, as ``predict`` runs); returns the folder.

    Raises:
        UserError: A bad checkpoint, format, setting or output, a network that does not export,
            or graphs that do not reproduce the model.
    """
    from rfmpose.api import DEFAULT_MODEL, DEFAULT_NUM_POINTS
    from rfmpose.export.folder import SUFFIXES, check_output, export_settings, write_folder
    from rfmpose.inference.checkpoints import load_pose_model
    from rfmpose.inference.named_models import checkpoint_path

    if fmt not in FORMATS:
        raise UserError(f"--format {fmt!r}; expected one of {', '.join(FORMATS)}")
    settings = InferenceSettings.of(settings)
    path = checkpoint_path(ckpt) if ckpt else DEFAULT_MODEL
    folder = Path(output) if output else Path(f"{path.stem}-{fmt}")
    check_output(folder)
    model, info = load_pose_model(path, device="cpu")
    if settings.cloud_filter is not None:  # the filter predict runs, not only the one it was trained with
        from rfmpose.inference.pipeline import build_component

        model.cloud_filter = build_component("cloud_filter", settings.cloud_filter)
    info["num_points"] = info["num_points"] or DEFAULT_NUM_POINTS
    if fmt == "onnx":
        from rfmpose.export.onnx import onnx_graphs as make_graphs
    else:
        from rfmpose.export.torchscript import torchscript_graphs as make_graphs
    exported = make_graphs(model, info["num_points"])
    graphs = {name: data for name, (data, _) in exported.items()}
    names = list(exported["encoder"][1]["outputs"])
    deviation = _check_runs(model, graphs, fmt, names, info["num_points"])
    written = export_settings(model, fmt, {n: s for n, (_, s) in exported.items()}, info, settings)
    write_folder(folder, {name + SUFFIXES[fmt]: data for name, data in graphs.items()}, written)
    sizes = ", ".join(f"{name}{SUFFIXES[fmt]} {len(data) / 1e6:.1f} MB" for name, data in graphs.items())
    print(f"rfmpose export: {path} -> {folder}/ ({sizes}; checked: poses within {deviation:.1g} of torch)")
    return folder


def main(opts: argparse.Namespace) -> int:
    """``rfmpose export``; returns 0."""
    given = {"num_candidates": opts.num_candidates, "steps": opts.steps, "keep_ratio": opts.keep_ratio}
    try:
        settings = InferenceSettings.of({key: value for key, value in given.items() if value is not None})
    except UserError as exc:  # name the option
        raise UserError("--" + str(exc).replace("_", "-", 2)) from None
    export_checkpoint(opts.ckpt, opts.format, opts.output, settings)
    return 0
