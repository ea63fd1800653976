"""Distributed helpers for manual optimisation (stage 2 under DDP).

PPO takes many backward passes per training step, which DDP's one-backward-per-forward reducer
does not fit: the stage switches DDP's own gradient sync off (:func:`disable_ddp_gradient_sync`)
and each optimiser step averages its gradients over the ranks itself (:func:`average_gradients`).
Early-stop and guard decisions use values reduced over the ranks (:func:`all_ranks`,
:func:`any_rank`), so every rank takes the same number of steps. Each function is a no-op, or
returns its input, in a single process.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


def world_size() -> int:
    """Processes of the default process group (1 without one)."""
    import torch.distributed as dist

    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def all_ranks(value: Tensor | float, op: str) -> float:
    """``value`` reduced over the ranks (``mean`` or ``max``), as a float."""
    world = world_size()
    if world == 1:
        return float(value)
    import torch.distributed as dist

    v = torch.as_tensor(value).detach().float().clone().reshape(1)
    dist.all_reduce(v, op=dist.ReduceOp.MAX if op == "max" else dist.ReduceOp.SUM)
    return float(v) / (world if op == "mean" else 1)


def any_rank(flags: list[bool]) -> list[bool]:
    """Each flag OR-ed over the ranks (one all-reduce)."""
    if world_size() == 1:
        return list(flags)
    import torch.distributed as dist

    v = torch.tensor([float(f) for f in flags])
    dist.all_reduce(v, op=dist.ReduceOp.MAX)
    return [bool(x > 0) for x in v]


def average_gradients(optimizer: torch.optim.Optimizer) -> None:
    """Average the gradients of ``optimizer``'s parameters over the ranks (one all-reduce).

    Every rank runs the same graph, so the same parameters have gradients everywhere.
    """
    world = world_size()
    if world == 1:
        return
    import torch.distributed as dist

    params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
    flat = torch.cat([p.grad.reshape(-1) for p in params])
    dist.all_reduce(flat)
    flat /= world
    offset = 0
    for p in params:
        p.grad.copy_(flat[offset : offset + p.numel()].view_as(p))
        offset += p.numel()


def disable_ddp_gradient_sync(trainer: Any) -> None:
    """Switch DDP's own gradient sync off for this training step (Lightning switches it back on
    after every forward, so this runs at the start of each step)."""
    from torch.nn.parallel import DistributedDataParallel

    model = getattr(trainer, "model", None) if trainer is not None else None
    if isinstance(model, DistributedDataParallel):
        model.require_backward_grad_sync = False
