"""How the sampler runs a model's networks: the runner interface and its two torch runners.

:meth:`rfmpose.models.pose_model.PoseModel.sample` is the one implementation of sampling (prior
draws, integration, critic scoring); it calls the networks only through a *runner*, so that a
backend changes how the networks run and nothing else:

* ``encode(points (B, N, 3))`` → the per-object outputs: ``feature (B, F)``, ``cond (B, C)`` (the
  velocity's first-layer feature term), ``size (B, 3)`` with a size head, ``critic_cond
  (B, hidden)`` with a critic;
* ``velocity(x (B, K, D), t, cond)`` → ``(B, K, D)``, with ``t`` as the integrator passes it
  (``x.shape[:-1]``);
* ``critic(x (M, D), t (M,), cond (M, hidden), local_points (M, P, 3) | None)`` → ``(M, 2)``;
* ``scorer(local (M, P, 3), half (M, 3))`` → ``(M, 2)`` (:mod:`rfmpose.models.scorer`);
* ``device``: where the sampler puts its tensors.

:class:`TorchNetworks` runs the model's own modules (the reference). :class:`FusedNetworks`
runs the velocity field as :class:`FusedVelocity`, the same function rearranged for inference:
the time term of the first head layer is computed once per step instead of once per candidate
(the built-in integrators pass one time per step), the heads are one block-diagonal matmul, and
the per-candidate layers write into buffers kept between steps; a PointNet encoder runs as
:class:`FusedPointNet`, a few clouds at a time. ``rfmpose.export.onnx`` exports
:class:`EncoderGraph`, :class:`FusedVelocity` and :class:`CriticGraph` and runs them with
onnxruntime behind the same interface.
"""

from __future__ import annotations

import contextlib
import threading
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

#: Precisions the torch runners take (``bf16``/``fp16``: the networks under autocast; the
#: sampler's state, the integration and the aggregation stay float32).
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}

_INPLACE = {"relu": torch.relu_, "silu": lambda x: F.silu(x, inplace=True)}


def single_time(t: Tensor | float) -> Tensor:
    """Times as ``(1, 1)`` when they hold one value, else ``(B, K)`` as given.

    The built-in integrators pass one time per step as a broadcast view (every stride 0), which
    holds one value by construction; anything else (a plugin's integrator) keeps its shape and
    gets one time embedding per candidate.
    """
    t = torch.as_tensor(t)
    if all(s == 0 or n == 1 for s, n in zip(t.stride(), t.shape)):
        return t.as_strided((1, 1), (1, 1))
    return t


#: Objects encoded at a time by :class:`FusedNetworks` and the onnx backend: the PointNet's
#: (points × 1024) activations of a few objects stay in the CPU's cache, which made a 32-object
#: batch encode about twice as fast on 2 cores (the result does not change).
ENCODER_CHUNK = 4


class FusedPointNet(nn.Module):
    """:class:`~rfmpose.models.encoders.PointNet` with the last layer's bias added after the
    max-pool: ``max_i(a_i + b) = max_i(a_i) + b`` exactly (rounding is monotone), which saves a
    pass over the largest activation.

    Args:
        encoder: The PointNet (shares its layers).
    """

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.feature_dim = encoder.feature_dim

    def forward(self, points: Tensor) -> Tensor:
        """Global features ``(B, feature_dim)`` of clouds ``(B, N, 3)``."""
        enc = self.encoder
        h = (points - points.mean(1, keepdim=True)) * enc.input_scale
        for layer in enc.layers[:-1]:
            h = torch.relu(layer(h))
        last = enc.layers[-1]
        b, n, c = h.shape
        return (h.reshape(b * n, c) @ last.weight.t()).view(b, n, -1).amax(1) + last.bias


class FusedPCN(nn.Module):
    """:class:`~rfmpose.models.encoders.PCNEncoder` rearranged for inference: the second stage's
    first layer reads ``[h_i, g]`` (point feature, global feature), so it is split as
    ``W·[h_i, g] + b = W_h·h_i + (W_g·g + b)``, the global term once per cloud and no
    concatenated input; the last layer's bias is added after the max-pool, as in
    :class:`FusedPointNet`.

    Args:
        encoder: The PCN encoder (shares its layers).
    """

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.feature_dim = encoder.feature_dim
        first = encoder.second[0]
        c = first.in_features // 2
        self.register_buffer("w_point", first.weight[:, :c].detach().clone(), persistent=False)
        self.register_buffer("w_global", first.weight[:, c:].detach().clone(), persistent=False)

    def forward(self, points: Tensor) -> Tensor:
        """Global features ``(B, feature_dim)`` of clouds ``(B, N, 3)``."""
        enc = self.encoder
        h = enc.first((points - points.mean(1, keepdim=True)) * enc.input_scale)
        b, n, c = h.shape
        offset = h.amax(1) @ self.w_global.t() + enc.second[0].bias             # (B, W)
        z = (h.reshape(b * n, c) @ self.w_point.t()).view(b, n, -1)
        if len(enc.second) == 1:  # the split layer is the last: its per-cloud term after the pool
            return z.amax(1) + offset
        z.add_(offset[:, None])
        for layer in enc.second[1:-1]:
            z = layer(z)
        last = enc.second[-1]
        return (z.reshape(b * n, -1) @ last.weight.t()).view(b, n, -1).amax(1) + last.bias


def fused_encoder(model: Any) -> nn.Module:
    """The model's encoder for inference: :class:`FusedPointNet` of a PointNet, :class:`FusedPCN`
    of a PCN encoder, else the encoder."""
    from rfmpose.models.encoders import PCNEncoder, PointNet

    if type(model.encoder) is PointNet:
        return FusedPointNet(model.encoder)
    if type(model.encoder) is PCNEncoder:
        return FusedPCN(model.encoder)
    return model.encoder


def encode_in_chunks(encode: Any, points: Tensor, chunk: int = ENCODER_CHUNK) -> dict[str, Tensor]:
    """``encode(points)`` of at most ``chunk`` clouds at a time, the outputs concatenated."""
    if points.shape[0] <= chunk:
        return encode(points)
    parts = [encode(part) for part in points.split(chunk)]
    return {name: torch.cat([p[name] for p in parts]) for name in parts[0]}


class EncoderGraph(nn.Module):
    """The per-object networks as one module: ``points → (feature, cond[, size][, critic_cond])``.

    Args:
        model: A :class:`~rfmpose.models.pose_model.PoseModel` (shares its modules).
        encoder: The point encoder to run (default: the model's).
    """

    def __init__(self, model: Any, encoder: nn.Module | None = None) -> None:
        super().__init__()
        self.model = model
        self.encoder = model.encoder if encoder is None else encoder

    def output_names(self) -> list[str]:
        """Names of :meth:`forward`'s outputs, in order."""
        names = ["feature", "cond"]
        if self.model.size is not None:
            names.append("size")
        if self.model.critic is not None:
            names.append("critic_cond")
        return names

    def forward(self, points: Tensor) -> tuple[Tensor, ...]:
        """Outputs named by :meth:`output_names` of clouds ``(B, N, 3)``."""
        m = self.model
        feature = self.encoder(points)
        out = [feature, m.velocity.condition(feature)]
        if m.size is not None:
            out.append(m.predict_size(points, feature))
        if m.critic is not None:
            out.append(m.critic.condition(feature))
        return tuple(out)


class CriticGraph(nn.Module):
    """The critic's network on flat states: ``(x (M, D), t (M,), cond (M, H)[, local (M, P, 3)])``."""

    def __init__(self, critic: nn.Module) -> None:
        super().__init__()
        self.critic = critic

    def forward(self, x: Tensor, t: Tensor, cond: Tensor, local_points: Tensor | None = None) -> Tensor:
        """Values ``(M, 2)``."""
        return self.critic(x, t, cond, local_points)


class FusedVelocity(nn.Module):
    """:meth:`VelocityNet.velocity <rfmpose.models.velocity.VelocityNet.velocity>` rearranged for
    inference, from a snapshot of its weights (equal to it up to float rounding).

    The first head layer is ``W_t·time(t) + W_p·pose(x) + cond``; ``W_t·time(t)`` is computed for
    the distinct times only (``t (1, 1)`` for one time per step), and the three heads' output
    layers are one ``(heads·hidden, D)`` block-diagonal matrix.

    Args:
        net: The :class:`~rfmpose.models.velocity.VelocityNet`.
        activation: Its activation name (``relu``, ``silu``, ``gelu``).
    """

    def __init__(self, net: nn.Module, activation: str = "relu") -> None:
        super().__init__()
        self.activation = activation
        fourier, time_linear = net.time_embed[0], net.time_embed[1]
        time_dim = time_linear.out_features
        weight = net.state_proj.weight.detach()
        self.register_buffer("freqs", fourier.freqs.detach().clone())
        self.register_buffer("time_w", time_linear.weight.detach().t().contiguous())
        self.register_buffer("time_b", time_linear.bias.detach().clone())
        self.register_buffer("time_proj", weight[:, :time_dim].t().contiguous())
        self.register_buffer("pose_proj", weight[:, time_dim:].t().contiguous())
        first, second = net.pose_embed[0], net.pose_embed[2]
        self.register_buffer("pose1_w", first.weight.detach().t().contiguous())
        self.register_buffer("pose1_b", first.bias.detach().clone())
        self.register_buffer("pose2_w", second.weight.detach().t().contiguous())
        self.register_buffer("pose2_b", second.bias.detach().clone())
        out_w = torch.zeros(len(net.out) * net.hidden_dim, net.pose_dim)
        col = 0
        for i, layer in enumerate(net.out):
            rows = slice(i * net.hidden_dim, (i + 1) * net.hidden_dim)
            out_w[rows, col:col + layer.out_features] = layer.weight.detach().t()
            col += layer.out_features
        self.register_buffer("out_w", out_w)
        self.register_buffer("out_b", torch.cat([layer.bias.detach() for layer in net.out]))

    def act(self, x: Tensor) -> Tensor:
        """The activation (out of place, for tracing and autocast)."""
        return {"relu": torch.relu, "silu": F.silu, "gelu": F.gelu}[self.activation](x)

    def time_term(self, t: Tensor) -> Tensor:
        """``W_t·time(t)``: ``t (...)`` → ``(..., heads·hidden)``."""
        proj = t[..., None].to(self.freqs.dtype) * self.freqs
        embedded = self.act(torch.cat([proj.sin(), proj.cos()], dim=-1) @ self.time_w + self.time_b)
        return embedded @ self.time_proj

    def forward(self, x: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """Velocities ``(B, K, D)`` of ``x (B, K, D)`` at times ``t`` ``(1, 1)`` or ``(B, K)``,
        with ``cond (B, heads·hidden)`` the objects' :meth:`VelocityNet.condition`."""
        h = self.act(x @ self.pose1_w + self.pose1_b)
        h = self.act(h @ self.pose2_w + self.pose2_b)
        pre = self.act(h @ self.pose_proj + (cond[:, None] + self.time_term(t)))
        return pre @ self.out_w + self.out_b


class _Buffers(threading.local):
    """Per-thread scratch tensors of :class:`FusedNetworks`, kept while the shape stays."""

    key: tuple = ()
    tensors: tuple = ()


class TorchNetworks:
    """The model's own modules, as :meth:`PoseModel.sample` has always run them (the reference).

    Args:
        model: The :class:`~rfmpose.models.pose_model.PoseModel`.
        precision: ``fp32``, or ``bf16``/``fp16`` to run the networks under autocast.
    """

    def __init__(self, model: Any, precision: str = "fp32") -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision {precision!r}; expected one of {', '.join(PRECISIONS)}")
        self.model, self.precision = model, precision
        self.encoder_graph = EncoderGraph(model)

    @property
    def device(self) -> torch.device:
        """The model's device."""
        return self.model.device

    def autocast(self) -> Any:
        """The autocast context of :attr:`precision` (none for ``fp32``)."""
        dtype = PRECISIONS[self.precision]
        if dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=dtype)

    def full(self, value: Tensor) -> Tensor:
        """A network output in the sampler's precision (float32 after a half-precision network)."""
        return value if self.precision == "fp32" else value.float()

    def encode(self, points: Tensor) -> dict[str, Tensor]:
        """The per-object outputs of clouds ``(B, N, 3)``."""
        with self.autocast():
            out = self.encoder_graph(points)
        return {name: self.full(value) for name, value in zip(self.encoder_graph.output_names(), out)}

    def velocity(self, x: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """Velocities ``(B, K, D)``."""
        with self.autocast():
            return self.full(self.model.velocity.velocity(x, t, cond))

    def critic(self, x: Tensor, t: Tensor, cond: Tensor, local_points: Tensor | None) -> Tensor:
        """Values ``(M, 2)``."""
        with self.autocast():
            return self.full(self.model.critic(x, t, cond, local_points))

    def scorer(self, local: Tensor, half: Tensor) -> Tensor:
        """Scores ``(M, 2)``."""
        with self.autocast():
            return self.full(self.model.scorer(local, half))


class FusedNetworks(TorchNetworks):
    """The model's encoder, critic and scorer, and its velocity field as :class:`FusedVelocity`.

    In float32 the per-candidate layers write into buffers reused from step to step (fresh
    output tensors, so a scheme that keeps two velocities, like Heun's, is safe); with
    ``compile`` the fused velocity is ``torch.compile``-d instead (dynamic shapes; its first call
    compiles, tens of seconds on a CPU).

    Args:
        model: The :class:`~rfmpose.models.pose_model.PoseModel` (its weights are snapshotted).
        precision: As in :class:`TorchNetworks`.
        compile: ``torch.compile`` the fused velocity.
    """

    def __init__(self, model: Any, precision: str = "fp32", compile: bool = False) -> None:
        super().__init__(model, precision)
        self.encoder_graph = EncoderGraph(model, fused_encoder(model))
        activation = str(model.spec.get("velocity", {}).get("activation", "relu"))
        self.fused = FusedVelocity(model.velocity, activation).to(model.device).eval()
        self.compiled = torch.compile(self.fused, dynamic=True) if compile else None
        self.buffers = _Buffers()
        self.time_terms: dict[float, Tensor] = {}

    def encode(self, points: Tensor) -> dict[str, Tensor]:
        """The per-object outputs of clouds ``(B, N, 3)``, :data:`ENCODER_CHUNK` clouds at a time."""
        return encode_in_chunks(super().encode, points)

    def velocity(self, x: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        """Velocities ``(B, K, D)`` of ``x (B, K, D)``."""
        t = single_time(t)
        if self.compiled is not None or self.precision != "fp32" or self.fused.activation not in _INPLACE:
            with self.autocast():
                module = self.fused if self.compiled is None else self.compiled
                return self.full(module(x, t, cond))
        return self._buffered(x, t, cond)

    def _scratch(self, rows: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
        key = (rows, dtype, device)
        if self.buffers.key != key:
            f = self.fused
            self.buffers.tensors = (torch.empty(rows, f.pose1_w.shape[1], dtype=dtype, device=device),
                                    torch.empty(rows, f.pose2_w.shape[1], dtype=dtype, device=device),
                                    torch.empty(rows, f.pose_proj.shape[1], dtype=dtype, device=device))
            self.buffers.key = key
        return self.buffers.tensors

    def _time_term(self, t: Tensor) -> Tensor:
        """``W_t·time(t)``, remembered per time on the CPU (a sampler asks for the same H times
        call after call; reading a GPU tensor's value would wait for the GPU)."""
        if t.numel() != 1 or t.device.type != "cpu":
            return self.fused.time_term(t)
        key = float(t)
        term = self.time_terms.get(key)
        if term is None or term.dtype != t.dtype:
            if len(self.time_terms) > 4096:
                self.time_terms.clear()
            term = self.time_terms[key] = self.fused.time_term(t)
        return term

    def _buffered(self, x: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        f, act = self.fused, _INPLACE[self.fused.activation]
        b, k, d = x.shape
        h1, h2, pre = self._scratch(b * k, x.dtype, x.device)
        bias = cond[:, None] + self._time_term(t.to(x))
        act(torch.addmm(f.pose1_b, x.reshape(b * k, d), f.pose1_w, out=h1))
        act(torch.addmm(f.pose2_b, h1, f.pose2_w, out=h2))
        torch.mm(h2, f.pose_proj, out=pre)
        act(pre.view(b, k, -1).add_(bias))
        return torch.addmm(f.out_b, pre, f.out_w).view(b, k, d)
