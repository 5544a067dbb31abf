"""Data parallel training (torchrun): the process group, per-rank RNG seeds, the DDP-wrapped loss, logged means.

Launched by ``torchrun --nproc-per-node N`` (``WORLD_SIZE`` > 1), every process runs the same training loop;
DistributedDataParallel averages gradients (NCCL on CUDA, each process on ``cuda:LOCAL_RANK``; gloo on the CPU).
"""

from __future__ import annotations

import os

import torch

__all__ = ["distributed_setup", "rank_step_seed", "DDPLoss", "mean_over_ranks", "finish"]


def distributed_setup(device_str: str):
    """(rank, world_size, device, initialised_here) from the torchrun environment (WORLD_SIZE, RANK, LOCAL_RANK).

    world_size 1 (no torchrun): nothing happens. Otherwise the default process group is initialised (unless it
    already is): NCCL on CUDA, with each process on ``cuda:LOCAL_RANK``; gloo on the CPU."""
    device = torch.device(device_str)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device, False
    import torch.distributed as dist

    rank = int(os.environ["RANK"])
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", rank)))
        torch.cuda.set_device(device)
    mine = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        mine = True
    if dist.get_world_size() != world or dist.get_rank() != rank:
        raise RuntimeError(f"process group (rank {dist.get_rank()}/{dist.get_world_size()}) does not match "
                           f"RANK={rank} WORLD_SIZE={world}")
    return rank, world, device, mine


def rank_step_seed(seed: int, rank: int, step: int) -> int:
    """Global-RNG seed of (seed, rank, step) for data-parallel runs (drop path, order shuffles): per rank, and
    resumable without saving every rank's RNG state."""
    return (seed * 1_000_003 + 104_729 * step + 7_919 * rank + 17) % (2**63)


class DDPLoss(torch.nn.Module):
    """A module whose ``forward(batch)`` is ``model.loss(batch)``, for DistributedDataParallel (its hooks run
    through ``forward``)."""

    def __init__(self, model):
        super().__init__()
        self.m = model

    def forward(self, batch):
        return self.m.loss(batch)


def mean_over_ranks(loss: float, parts: dict, device) -> tuple[float, dict]:
    """(loss, parts) averaged over the ranks (what rank 0 logs)."""
    import torch.distributed as dist

    keys = list(parts)
    vals = torch.tensor([loss] + [float(parts[k]) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(vals)
    vals = (vals / dist.get_world_size()).tolist()
    return vals[0], dict(zip(keys, vals[1:]))


def finish(own_group: bool) -> None:
    """Wait for every rank (rank 0's files are complete before any process returns); tear the group down when
    this run initialised it."""
    import torch.distributed as dist

    dist.barrier()
    if own_group:
        dist.destroy_process_group()
