"""torch.distributed plumbing for ``torchrun``: process group, device, sharding, reductions.

Shared by training (:mod:`voxeltto.train.loop`), the windows of one reconstruction
(:mod:`voxeltto.pipeline.windows`) and ``voxeltto eval`` (:mod:`voxeltto.eval.runner`).
One process per GPU (or CPU worker). ``torchrun`` sets RANK / WORLD_SIZE / LOCAL_RANK /
MASTER_ADDR / MASTER_PORT; without them everything runs as a single process and no process group
is created. The backend is NCCL when the device is CUDA and gloo otherwise.

Commands (see also ``docs/training.md``)::

    # 1 GPU (or CPU)
    voxeltto train configs/paper.yaml run.out_dir=runs/p1
    # 2 GPUs on one machine
    torchrun --standalone --nproc_per_node=2 -m voxeltto.train configs/paper.yaml
    # several nodes (run on every node; NODE_RANK = 0..N-1, HOST = node 0's address)
    torchrun --nnodes=N --nproc_per_node=8 --node_rank=$NODE_RANK \\
        --rdzv_backend=c10d --rdzv_endpoint=$HOST:29500 --rdzv_id=voxeltto \\
        -m voxeltto.train configs/paper.yaml
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from voxeltto.core.errors import ConfigError

__all__ = ["DistInfo", "init_distributed", "shutdown_distributed", "shard", "all_reduce_mean",
           "barrier", "broadcast_object", "all_gather_object", "gather_object", "env_world_size"]


@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None       # None: no process group (single process)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.backend is not None


def _pick_device(device: str, local_rank: int) -> torch.device:
    if device == "cpu":
        return torch.device("cpu")
    if device == "cuda" or (device == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise ConfigError("run.device is 'cuda' but torch sees no CUDA device")
        if local_rank >= torch.cuda.device_count():
            raise ConfigError(f"LOCAL_RANK {local_rank} but only {torch.cuda.device_count()} CUDA devices")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def env_world_size() -> int:
    """The WORLD_SIZE ``torchrun`` set (1 outside torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def init_distributed(device: str = "auto") -> DistInfo:
    """Join the ``torchrun`` process group if there is one; pick this rank's device."""
    world = env_world_size()
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = _pick_device(device, local)
    if world <= 1:
        return DistInfo(0, 1, 0, dev, None)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if not dist.is_initialized():
        kw = {"device_id": dev} if dev.type == "cuda" else {}
        dist.init_process_group(backend=backend, rank=rank, world_size=world, **kw)
    return DistInfo(rank, world, local, dev, backend)


def shutdown_distributed(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        # all ranks reach teardown before any closes its connections: a rank leaving early made
        # gloo abort the other one ("terminate called without an active exception") at exit
        try:
            dist.barrier()
        finally:
            dist.destroy_process_group()


def shard(items: list, rank: int, world_size: int) -> list:
    """This rank's share of a global list: items ``rank, rank + world, ...`` (equal sizes required)."""
    if len(items) % world_size:
        raise ValueError(f"{len(items)} items cannot be split evenly over {world_size} ranks")
    return items[rank::world_size]


def all_reduce_mean(x: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Mean of ``x`` over ranks (a copy; ``x`` itself is left alone)."""
    if not info.enabled:
        return x.clone()
    y = x.detach().clone()
    dist.all_reduce(y, op=dist.ReduceOp.SUM)
    return y / info.world_size


def barrier(info: DistInfo) -> None:
    if info.enabled:
        if info.backend == "nccl":
            dist.barrier(device_ids=[info.device.index])
        else:
            dist.barrier()


def broadcast_object(obj, info: DistInfo, src: int = 0):
    """``obj`` from rank ``src`` on every rank (picklable objects; only between our own ranks)."""
    if not info.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def all_gather_object(obj, info: DistInfo) -> list:
    if not info.enabled:
        return [obj]
    out = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def gather_object(obj, info: DistInfo, dst: int = 0) -> list | None:
    """Every rank's ``obj`` on rank ``dst`` (in rank order; None on the other ranks)."""
    if not info.enabled:
        return [obj]
    out = [None] * info.world_size if info.rank == dst else None
    dist.gather_object(obj, out, dst=dst)
    return out
