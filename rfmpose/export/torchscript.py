"""TorchScript graphs of a model: the graphs of :func:`rfmpose.export.graphs.model_graphs`, traced.

Load one with ``torch.jit.load(path)`` (C++: ``torch::jit::load``); each takes and returns the
tensors its ONNX twin does, with the same dynamic axes (tracing records shapes symbolically for
these networks; the encoder is traced with the model's number of points).
:class:`TorchScriptNetworks` runs them behind the sampler (what ``rfmpose export`` checks them with).
"""

from __future__ import annotations

import io
import warnings
from typing import Any

import torch

from rfmpose.errors import UserError
from rfmpose.export.graphs import model_graphs
from rfmpose.models.networks import single_time


def torchscript_graphs(model: Any, num_points: int) -> dict[str, tuple[bytes, dict[str, Any]]]:
    """The model's graphs as saved TorchScript: ``{name: (file bytes, shapes)}``.

    Raises:
        UserError: A network that cannot be traced.
    """
    model = model.to("cpu").eval()
    out = {}
    for graph in model_graphs(model, num_points):
        buffer = io.BytesIO()
        try:
            with warnings.catch_warnings(), torch.no_grad():
                warnings.simplefilter("ignore")  # tracer notes on Python-side shape checks
                traced = torch.jit.trace(graph.module, tuple(graph.inputs.values()), check_trace=False)
                torch.jit.save(traced, buffer)
        except Exception as exc:  # tracing raises many kinds; the message says which network
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
            raise UserError(f"the {graph.name} network cannot be traced to TorchScript "
                            f"({type(exc).__name__}: {first})") from None
        out[graph.name] = (buffer.getvalue(), graph.shapes())
    return out


class TorchScriptNetworks:
    """The sampler's runner (:mod:`rfmpose.models.networks`) over saved TorchScript graphs."""

    device = torch.device("cpu")

    def __init__(self, graphs: dict[str, bytes], output_names: list[str]) -> None:
        self.graphs = {name: torch.jit.load(io.BytesIO(data)) for name, data in graphs.items()}
        self.output_names = output_names

    def encode(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        """The per-object outputs."""
        return dict(zip(self.output_names, self.graphs["encoder"](points)))

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Velocities ``(B, K, D)``."""
        return self.graphs["velocity"](x, single_time(t).to(x), cond)

    def critic(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, local_points: Any) -> torch.Tensor:
        """Values ``(M, 2)``."""
        args = (x, t, cond) if local_points is None else (x, t, cond, local_points)
        return self.graphs["critic"](*args)

    def scorer(self, local: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
        """Scores ``(M, 2)``."""
        return self.graphs["scorer"](local, half)
