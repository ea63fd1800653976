"""The graphs a model is exported as: which modules, their example inputs and their dynamic axes.

The graphs of the networks of :mod:`rfmpose.models.networks` (the sampling loop around them is
not exported: it stays :meth:`PoseModel.sample <rfmpose.models.pose_model.PoseModel.sample>`, or
the few lines of numpy in docs/deployment.md):

* ``encoder``: ``points (batch, points, 3)`` → ``feature``, ``cond`` (+ ``size``, + ``critic_cond``);
* ``velocity``: ``x (batch, candidates, D)``, ``t (time_batch, time_candidates)`` (``(1, 1)``: one
  time for all), ``cond (batch, C)`` → ``v (batch, candidates, D)``;
* ``critic`` (stage 2): ``x (states, D)``, ``t (states,)``, ``cond (states, H)`` (+ ``local_points
  (states, P, 3)``) → ``values (states, 2)``.
* ``scorer`` (stage=scorer): ``local (candidates, P, 3)``, ``half (candidates, 3)`` → ``scores
  (candidates, 2)`` (:mod:`rfmpose.models.scorer`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from rfmpose.models.networks import CriticGraph, EncoderGraph, FusedVelocity, fused_encoder


@dataclass
class Graph:
    """One exported network.

    Attributes:
        name: ``encoder``, ``velocity``, ``critic`` or ``scorer``.
        module: The module traced.
        inputs: Example inputs by name, in the order of ``forward``.
        outputs: Output names, in order.
        dynamic: Named dynamic axes of every input and output (axis index → name).
    """

    name: str
    module: nn.Module
    inputs: dict[str, Tensor]
    outputs: list[str]
    dynamic: dict[str, dict[int, str]]

    def shapes(self) -> dict[str, dict[str, list[Any]]]:
        """Input and output shapes, dynamic axes by name (the JSON's description of the graph)."""
        with torch.no_grad():
            results = self.module(*self.inputs.values())
        results = results if isinstance(results, tuple) else (results,)

        def shape(name: str, tensor: Tensor) -> list[Any]:
            axes = self.dynamic.get(name, {})
            return [axes.get(i, int(n)) for i, n in enumerate(tensor.shape)]

        return {"inputs": {k: shape(k, v) for k, v in self.inputs.items()},
                "outputs": {k: shape(k, v) for k, v in zip(self.outputs, results)}}


def model_graphs(model: Any, num_points: int) -> list[Graph]:
    """The graphs of a :class:`~rfmpose.models.pose_model.PoseModel` (on the CPU, eval mode),
    traced with ``num_points`` points per cloud."""
    gen = torch.Generator().manual_seed(0)
    batch, k, d = 2, 3, model.pose.dim
    encoder = EncoderGraph(model, fused_encoder(model)).eval()
    points = torch.randn(batch, num_points, 3, generator=gen) * 0.05 + torch.tensor([0.0, 0.0, 0.8])
    enc_out = encoder.output_names()
    graphs = [Graph("encoder", encoder, {"points": points}, enc_out,
                    {"points": {0: "batch", 1: "points"}, **{name: {0: "batch"} for name in enc_out}})]
    activation = str(model.spec.get("velocity", {}).get("activation", "relu"))
    velocity = FusedVelocity(model.velocity, activation).eval()
    with torch.no_grad():
        outputs = dict(zip(enc_out, encoder(points)))
    graphs.append(Graph("velocity", velocity, {"x": torch.randn(batch, k, d, generator=gen),
                                               "t": torch.full((1, 1), 0.5), "cond": outputs["cond"]}, ["v"],
                        {"x": {0: "batch", 1: "candidates"}, "t": {0: "time_batch", 1: "time_candidates"},
                         "cond": {0: "batch"}, "v": {0: "batch", 1: "candidates"}}))
    if model.critic is not None:
        m = batch * k
        inputs = {"x": torch.randn(m, d, generator=gen), "t": torch.full((m,), 0.95),
                  "cond": outputs["critic_cond"].repeat_interleave(k, 0)}
        if model.critic.num_points:
            inputs["local_points"] = torch.randn(m, model.critic.num_points, 3, generator=gen)
        graphs.append(Graph("critic", CriticGraph(model.critic).eval(), inputs, ["values"],
                            {**{name: {0: "states"} for name in inputs}, "values": {0: "states"}}))
    if model.scorer is not None:
        m = batch * k
        inputs = {"local": torch.randn(m, model.scorer.num_points, 3, generator=gen) * 0.05,
                  "half": torch.full((m, 3), 0.05)}
        graphs.append(Graph("scorer", model.scorer.eval(), inputs, ["scores"],
                            {"local": {0: "candidates"}, "half": {0: "candidates"}, "scores": {0: "candidates"}}))
    return graphs
