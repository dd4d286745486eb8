"""Process-group set-up for the trainer: torchrun's environment, the backend and small collectives.

One code path serves a single process (no process group at all) and `torchrun` with any number
of processes and nodes: torchrun exports RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and
MASTER_PORT, and `init_process_group` reads them (`env://`). The backend is NCCL when the
process trains on a CUDA device and gloo on the CPU.

Collectives here move only small values (flags, RNG states) and are called at log and
checkpoint steps, never inside the per-step hot path.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from lpwm.utils import resolve_device


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in the job: global rank, number of processes, rank on its node."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """True on the process that writes the run folder (global rank 0)."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def dist_info_from_env(env: Mapping[str, str] | None = None) -> DistInfo:
    """Read RANK / WORLD_SIZE / LOCAL_RANK as torchrun sets them; all absent means one process."""
    env = os.environ if env is None else env
    values = {}
    for name, default in (("RANK", 0), ("WORLD_SIZE", 1), ("LOCAL_RANK", 0)):
        raw = env.get(name)
        if raw is None or raw == "":
            values[name] = default
            continue
        try:
            values[name] = int(raw)
        except ValueError:
            raise ValueError(f"environment variable {name}={raw!r} is not an integer") from None
    info = DistInfo(values["RANK"], values["WORLD_SIZE"], values["LOCAL_RANK"])
    if info.world_size < 1 or not 0 <= info.rank < info.world_size or info.local_rank < 0:
        raise ValueError(f"inconsistent torchrun environment: RANK={info.rank}, "
                         f"WORLD_SIZE={info.world_size}, LOCAL_RANK={info.local_rank}")
    return info


def setup_distributed(device_spec: str) -> tuple[DistInfo, torch.device]:
    """Resolve the device (`lpwm.utils.resolve_device`: under torchrun "auto" and "cuda" mean
    the GPU numbered LOCAL_RANK on this node) and, under torchrun, join the process group
    (idempotent)."""
    info = dist_info_from_env()
    device = resolve_device(device_spec, "train.device", local_rank=info.local_rank,
                            world_size=info.world_size)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if info.distributed and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if "MASTER_ADDR" not in os.environ:
            raise ValueError("WORLD_SIZE > 1 but MASTER_ADDR is not set: start multi-process "
                             "training with torchrun (python -m torch.distributed.run)")
        dist.init_process_group(backend=backend, rank=info.rank, world_size=info.world_size)
    return info, device


def shutdown_distributed(wait: bool = True) -> None:
    """Leave the process group if this process joined one.

    With wait (a normal end, reached by every process), each first waits at a barrier: a gloo
    process that tears its group down while a peer is still finishing (rank 0 writing the last
    checkpoint, say) can make that peer abort at exit ("terminate called without an active
    exception")."""
    if dist.is_available() and dist.is_initialized():
        if wait and dist.get_world_size() > 1:
            dist.barrier()
        dist.destroy_process_group()


def _active() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def all_reduce_max(values: torch.Tensor) -> torch.Tensor:
    """Element-wise maximum over all processes (a no-op in a single process)."""
    if _active():
        dist.all_reduce(values, op=dist.ReduceOp.MAX)
    return values


def all_reduce_sum(values: torch.Tensor) -> torch.Tensor:
    """Element-wise sum over all processes (a no-op in a single process)."""
    if _active():
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def all_gather_objects(obj: Any) -> list[Any]:
    """One value from each process, in rank order. Values travel between live processes of
    this job only (never through a file), so nothing read from disk is unpickled."""
    if not _active():
        return [obj]
    out: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """The value held by process `src`, on every process."""
    if not _active():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]
