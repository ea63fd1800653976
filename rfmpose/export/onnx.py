"""ONNX graphs of a model and the onnxruntime backend that runs them.

:func:`onnx_graphs` exports the graphs of :func:`rfmpose.export.graphs.model_graphs` in memory
(torch's TorchScript-based exporter, ``dynamo=False``: it needs no package beyond torch; opset
:data:`OPSET`); :func:`rfmpose.export.folder.write_export` writes them with the JSON of what
running them needs. :class:`OnnxNetworks` is the sampler's runner (:mod:`rfmpose.models.networks`)
over onnxruntime sessions, from a model (exported on the fly) or from an export folder.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rfmpose.errors import UserError
from rfmpose.export.folder import read_settings
from rfmpose.export.graphs import model_graphs
from rfmpose.models.networks import encode_in_chunks, single_time

#: ONNX opset of the exported graphs.
OPSET = 17

_INSTALL = "pip install 'rfmpose[onnx]' (onnx and onnxruntime)"


def _onnxruntime() -> Any:
    try:
        import onnxruntime
    except ImportError:
        raise UserError(f"backend=onnx needs onnxruntime, which is not installed: {_INSTALL}") from None
    return onnxruntime


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence file descriptor 1: on a failure the exporter's C++ side prints the whole traced
    graph (thousands of lines) there, ahead of the one-line error."""
    sys.stdout.flush()
    saved, devnull = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def onnx_graphs(model: Any, num_points: int) -> dict[str, tuple[bytes, dict[str, Any]]]:
    """The model's graphs as ONNX: ``{name: (model bytes, shapes)}``.

    Raises:
        UserError: The onnx package missing, or a network that the exporter cannot trace (a
            plugin's encoder, say).
    """
    try:
        import onnx  # noqa: F401  (torch's exporter writes the graphs with it)
    except ImportError:
        raise UserError(f"exporting ONNX graphs needs the onnx package, which is not installed: {_INSTALL}") from None
    model = model.to("cpu").eval()
    out = {}
    for graph in model_graphs(model, num_points):
        buffer = io.BytesIO()
        try:
            with warnings.catch_warnings(), torch.no_grad(), _quiet_stdout():
                warnings.simplefilter("ignore")  # the exporter's deprecation and tracer notes
                torch.onnx.export(graph.module, tuple(graph.inputs.values()), buffer, dynamo=False,
                                  input_names=list(graph.inputs), output_names=graph.outputs,
                                  dynamic_axes=graph.dynamic, opset_version=OPSET, do_constant_folding=True)
        except Exception as exc:  # the exporter raises many kinds; the message says which network
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
            raise UserError(f"the {graph.name} network ({model.spec.get(graph.name, '')}) cannot be exported "
                            f"to ONNX ({type(exc).__name__}: {first})") from None
        out[graph.name] = (buffer.getvalue(), graph.shapes())
    return out


class OnnxNetworks:
    """The sampler's runner (see :mod:`rfmpose.models.networks`) over onnxruntime sessions, on
    the CPU.

    Args:
        graphs: ``{"encoder", "velocity"[, "critic"][, "scorer"]}``: ONNX model bytes or file paths.
        output_names: Names of the encoder's outputs, in order.
        threads: Intra-op threads of each session (default: torch's thread count).
    """

    device = torch.device("cpu")

    def __init__(self, graphs: dict[str, Any], output_names: list[str], threads: int | None = None) -> None:
        ort = _onnxruntime()
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(threads or torch.get_num_threads())
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.sessions = {name: ort.InferenceSession(str(g) if isinstance(g, Path) else g, options,
                                                    providers=["CPUExecutionProvider"])
                         for name, g in graphs.items()}
        self.output_names = list(output_names)

    @classmethod
    def from_model(cls, model: Any, num_points: int, threads: int | None = None) -> "OnnxNetworks":
        """Export ``model``'s graphs in memory and open them (a few seconds)."""
        _onnxruntime()
        graphs = onnx_graphs(model, num_points)
        names = list(graphs["encoder"][1]["outputs"])
        return cls({name: data for name, (data, _) in graphs.items()}, names, threads)

    @classmethod
    def from_folder(cls, folder: str | Path, threads: int | None = None) -> "OnnxNetworks":
        """Open the graphs of an export folder (``rfmpose export CKPT --format onnx``)."""
        folder = Path(folder)
        settings = read_settings(folder, "onnx")
        graphs = {name: folder / g["file"] for name, g in settings["graphs"].items()}
        return cls(graphs, list(settings["graphs"]["encoder"]["outputs"]), threads)

    @staticmethod
    def _array(x: Tensor) -> np.ndarray:
        return np.ascontiguousarray(x.detach().to("cpu", torch.float32).numpy())

    def encode(self, points: Tensor) -> dict[str, Tensor]:
        """The per-object outputs of clouds ``(B, N, 3)``, a few clouds at a time."""

        def run(part: Tensor) -> dict[str, Tensor]:
            outs = self.sessions["encoder"].run(None, {"points": self._array(part)})
            return {name: torch.from_numpy(value) for name, value in zip(self.output_names, outs)}

        return encode_in_chunks(run, points)

    def velocity(self, x: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """Velocities ``(B, K, D)``."""
        feed = {"x": self._array(x), "t": self._array(single_time(t)), "cond": self._array(cond)}
        return torch.from_numpy(self.sessions["velocity"].run(None, feed)[0])

    def critic(self, x: Tensor, t: Tensor, cond: Tensor, local_points: Tensor | None) -> Tensor:
        """Values ``(M, 2)``."""
        if "critic" not in self.sessions:
            raise UserError("this ONNX export has no critic graph (a stage=fm model); use ranker=none")
        feed = {"x": self._array(x), "t": self._array(t), "cond": self._array(cond)}
        if local_points is not None:
            feed["local_points"] = self._array(local_points)
        return torch.from_numpy(self.sessions["critic"].run(None, feed)[0])

    def scorer(self, local: Tensor, half: Tensor) -> Tensor:
        """Scores ``(M, 2)``."""
        if "scorer" not in self.sessions:
            raise UserError("this ONNX export has no scorer graph; export the model again with this rfmpose")
        feed = {"local": self._array(local), "half": self._array(half)}
        return torch.from_numpy(self.sessions["scorer"].run(None, feed)[0])
