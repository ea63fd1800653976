"""Inference backends: how the sampler runs a model's networks (``backend=`` of eval, predict, track).

Every backend is a runner of :mod:`rfmpose.models.networks` handed to
:meth:`PoseModel.estimate <rfmpose.models.pose_model.PoseModel.estimate>`; the sampling loop
(prior draws, integration, critic scoring, ranking, aggregation) is the model's, the same for all.

| backend | networks |
|---|---|
| ``torch`` | the model's own modules (the reference) |
| ``fused`` | the velocity field as one fused graph with buffers reused between steps (exact) |
| ``compiled`` | ``fused`` through ``torch.compile`` (its first call compiles) |
| ``onnx`` | the exported graphs in onnxruntime, CPU (``pip install 'rfmpose[onnx]'``) |

``precision`` (``fp32``, ``bf16``, ``fp16``) runs the torch backends' networks under autocast;
the sampler's state stays float32.
"""

from __future__ import annotations

from typing import Any

from rfmpose.errors import UserError

#: Backend names, in the order of docs/deployment.md's table.
BACKENDS = ("torch", "fused", "compiled", "onnx")

def make_networks(model: Any, backend: str, precision: str, num_points: int, threads: int | None = None) -> Any:
    """The runner of ``model``'s networks for ``backend``.

    Args:
        model: The :class:`~rfmpose.models.pose_model.PoseModel`, on its device, in eval mode.
        backend: One of :data:`BACKENDS` (the default, ``fused``, is
            :class:`~rfmpose.inference.settings.InferenceSettings`'s: the reference ``torch``
            poses within 1e-6, faster; docs/deployment.md).
        precision: ``fp32``, ``bf16`` or ``fp16`` (torch backends only).
        num_points: Points per cloud (the ONNX encoder is traced with them).
        threads: onnxruntime's intra-op threads (default: torch's).

    Raises:
        UserError: An unknown backend or precision, ``onnx`` on a GPU or in half precision, or
            onnxruntime missing.
    """
    from rfmpose.models.networks import PRECISIONS, FusedNetworks, TorchNetworks

    if backend not in BACKENDS:
        raise UserError(f"backend={backend!r}; expected one of {', '.join(BACKENDS)}")
    if precision not in PRECISIONS:
        raise UserError(f"precision={precision!r}; expected one of {', '.join(PRECISIONS)}")
    if backend == "onnx":
        if model.device.type != "cpu":
            raise UserError(f"backend=onnx runs on the CPU (onnxruntime's CPU provider), not {model.device}; "
                            "use device=cpu, or a torch backend on the GPU")
        if precision != "fp32":
            raise UserError(f"backend=onnx runs float32 graphs; precision={precision} is for the torch backends")
        from rfmpose.export.onnx import OnnxNetworks

        return OnnxNetworks.from_model(model, num_points, threads=threads)
    if backend == "torch":
        return TorchNetworks(model, precision)
    return FusedNetworks(model, precision, compile=backend == "compiled")
