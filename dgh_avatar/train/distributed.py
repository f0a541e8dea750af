"""Distributed training helpers (torchrun, gloo): rank and world size from the environment, the
process group's lifetime, gathering per-rank state, and the replicas' parameter check.

Convention:
    Under ``torchrun`` (``WORLD_SIZE`` > 1) each rank draws its own batches and rank 0 writes the
    files; with one process every helper is a no-op that needs no ``torch.distributed``.
"""
from __future__ import annotations

import os

import torch


def dist_env() -> tuple[int, int]:
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def init_dist(world: int) -> bool:
    if world <= 1:
        return False
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return True


def tears_down_its_process_group(fn):
    """Destroy the gloo process group that ``fn`` created (under torchrun) when it returns or raises.
    Left alive, its background threads can abort the process at interpreter exit ("terminate called
    without an active exception", exit -6) after the run has finished. A group the caller created
    before is left to the caller."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import torch.distributed as dist

        owned = dist_env()[1] > 1 and not (dist.is_available() and dist.is_initialized())
        try:
            return fn(*args, **kwargs)
        finally:
            if owned and dist.is_initialized():
                dist.destroy_process_group()

    return wrapper


def gather(obj, world: int) -> list:
    if world <= 1:
        return [obj]
    import torch.distributed as dist

    out = [None] * world
    dist.all_gather_object(out, obj)
    return out


def replica_difference(model: torch.nn.Module, world: int) -> float:
    """Largest absolute difference of any parameter between rank 0 and the other ranks."""
    if world <= 1:
        return 0.0
    import torch.distributed as dist

    flat = torch.cat([p.detach().reshape(-1) for p in model.parameters()]).double()
    ref = flat.clone()
    dist.broadcast(ref, 0)
    diff = (flat - ref).abs().max()
    dist.all_reduce(diff, op=dist.ReduceOp.MAX)
    return float(diff)
