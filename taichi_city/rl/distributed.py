"""Data-parallel PPO helpers over torch.distributed (gloo on CPU, NCCL on CUDA), started by torchrun.

Each rank steps its own slice of the drones in its own env; gradients are averaged across ranks after
every minibatch, so every rank applies the same Adam step to the same weights (broadcast from rank 0 at
the start). Without torchrun (no `WORLD_SIZE` in the environment) everything here is the identity and
costs nothing, so the training file has one code path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn


@dataclass(frozen=True)
class World:
    """This process's place among the ranks."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the one that logs and writes checkpoints."""
        return self.rank == 0

    def shard(self, n: int) -> slice:
        """This rank's contiguous share of `n` items (`n` divisible by the world size)."""
        per = n // self.size
        return slice(self.rank * per, (self.rank + 1) * per)


def init(device: str) -> World:
    """Join the process group torchrun describes (`RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR`, ...).

    On CUDA each rank sees only its own GPU (`CUDA_VISIBLE_DEVICES` narrowed to the local rank's before
    Taichi or torch touch CUDA), so `cuda` means that GPU for both the env and the networks.
    """
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size == 1:
        return World()
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device == "cuda":
        visible = os.environ.get("CUDA_VISIBLE_DEVICES")
        gpus = visible.split(",") if visible else [str(i) for i in range(torch.cuda.device_count())]
        if local_rank >= len(gpus):
            raise RuntimeError(f"local rank {local_rank} has no GPU: {len(gpus)} visible on this node; "
                               "start at most one process per GPU (--nproc_per_node)")
        os.environ["CUDA_VISIBLE_DEVICES"] = gpus[local_rank]
    dist.init_process_group("nccl" if device == "cuda" else "gloo", rank=rank, world_size=size)
    return World(rank, size, local_rank)


def active() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def all_sum(t: torch.Tensor) -> torch.Tensor:
    """Sum `t` over the ranks, in place; returns it."""
    if active():
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def broadcast_module(module: nn.Module) -> None:
    """Give every rank rank 0's parameters and buffers."""
    if active():
        for t in module.state_dict().values():
            dist.broadcast(t, src=0)


def broadcast_object(obj: object) -> object:
    """Rank 0's `obj` on every rank (a run name, say)."""
    if not active():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def average_gradients(params: list[torch.Tensor]) -> None:
    """Replace each gradient by its mean over the ranks (one flat all-reduce)."""
    if not active():
        return
    grads = [p.grad for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= dist.get_world_size()
    offset = 0
    for g in grads:
        g.copy_(flat[offset : offset + g.numel()].view_as(g))
        offset += g.numel()


def global_mean_std(x: torch.Tensor, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and unbiased standard deviation of `x` joined over the ranks (`count` elements in all),
    in two passes (as `torch.std`), so one rank with the whole minibatch gets the same figures."""
    mean = all_sum(x.sum().reshape(1)) / count
    var = all_sum(((x - mean) ** 2).sum().reshape(1)) / max(count - 1, 1)
    return mean[0], var.sqrt()[0]


def close() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def world_size() -> int:
    return dist.get_world_size() if active() else 1


def cores_per_process() -> int:
    """This process's share of the machine's usable cores (torchrun's LOCAL_WORLD_SIZE processes share them)."""
    from taichi_city.threads import usable_cores

    return max(1, usable_cores() // int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
