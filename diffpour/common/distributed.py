"""Data-parallel training: which rank this process is, and what the ranks share.

A run started by ``torchrun`` (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``, ...
in the environment) or as a Slurm job of several tasks (hydra/launcher=slurm) joins one
process group: gloo for CPU tensors, NCCL for CUDA tensors where CUDA is available. Every
other run is a single process, and nothing here changes what it does.
"""

from __future__ import annotations

import os
import random
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

# Rank 0 may collect the dataset on first use while the other ranks wait for it; torchrun
# tears the group down as soon as one rank dies, so a long timeout costs nothing.
TIMEOUT = timedelta(hours=2)
ENV_KEYS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE")


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


_info = DistInfo()
_launch_time: datetime | None = None


def _int_var(env: Mapping[str, str], key: str, default: int | None = None) -> int:
    value = env.get(key)
    if value is None:
        if default is None:
            raise ValueError(f"{key} is not set; torchrun sets {', '.join(ENV_KEYS)} together")
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{key}={value!r} is not an integer") from None


def info_from_env(env: Mapping[str, str] = os.environ) -> DistInfo:
    """The ranks described by torchrun's variables; one process when WORLD_SIZE is unset."""
    world_size = _int_var(env, "WORLD_SIZE", 1)
    if world_size < 1:
        raise ValueError(f"WORLD_SIZE={world_size}: expected at least 1")
    if world_size == 1:
        return DistInfo()
    rank = _int_var(env, "RANK")
    local_rank = _int_var(env, "LOCAL_RANK", rank)
    local_world_size = _int_var(env, "LOCAL_WORLD_SIZE", world_size)
    if not 0 <= rank < world_size:
        raise ValueError(f"RANK={rank} is outside [0, WORLD_SIZE={world_size})")
    if local_world_size < 1 or world_size % local_world_size:
        raise ValueError(
            f"WORLD_SIZE={world_size} is not a multiple of LOCAL_WORLD_SIZE="
            f"{local_world_size}: every node must run the same number of processes"
        )
    if not 0 <= local_rank < local_world_size:
        raise ValueError(
            f"LOCAL_RANK={local_rank} is outside [0, LOCAL_WORLD_SIZE={local_world_size})"
        )
    return DistInfo(rank, world_size, local_rank, local_world_size)


def _export_slurm_task_env() -> None:
    """A submitit job of several tasks (one per GPU) describes its ranks as torchrun does."""
    if "RANK" in os.environ or "SUBMITIT_EXECUTOR" not in os.environ:
        return
    import submitit

    if submitit.JobEnvironment().num_tasks <= 1:
        return
    job = submitit.helpers.TorchDistributedEnvironment()
    # The first node of the job hosts the rendezvous unless MASTER_ADDR says otherwise;
    # every task keeps all GPUs visible and takes cuda:LOCAL_RANK (see rank_device).
    os.environ.setdefault("MASTER_ADDR", job.master_addr)
    os.environ.setdefault("MASTER_PORT", str(job.master_port))
    os.environ.update(RANK=str(job.rank), WORLD_SIZE=str(job.world_size),
                      LOCAL_RANK=str(job.local_rank), LOCAL_WORLD_SIZE=str(job.local_world_size))


def _backend() -> str:
    if torch.cuda.is_available() and dist.is_nccl_available():
        return "cpu:gloo,cuda:nccl"
    return "gloo"


def init() -> DistInfo:
    """Join the process group that this process's launcher describes (idempotent).

    Rank 0's clock is shared as :func:`launch_time`, so that every rank resolves the same
    run directory.
    """
    global _info, _launch_time
    if dist.is_available() and dist.is_initialized():
        if not _info.enabled:  # joined by the caller's own code
            _info = info_from_env()
        return _info
    _export_slurm_task_env()
    info = info_from_env()
    if not info.enabled:
        return info
    if torch.cuda.is_available():
        torch.cuda.set_device(info.local_rank % torch.cuda.device_count())
    dist.init_process_group(
        backend=_backend(), rank=info.rank, world_size=info.world_size, timeout=TIMEOUT
    )
    _info = info
    _launch_time = broadcast_object(datetime.now() if info.is_main else None)
    return info


def current() -> DistInfo:
    return _info


def shutdown() -> None:
    global _info
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
    _info = DistInfo()


def launch_time() -> datetime:
    """When this run started: rank 0's clock under several processes, else the first call."""
    global _launch_time
    if _launch_time is None:
        _launch_time = datetime.now()
    return _launch_time


def rank_device(device: torch.device) -> torch.device:
    """This rank's device: ``cuda:LOCAL_RANK`` when several processes train on CUDA."""
    if not _info.enabled or device.type != "cuda":
        return device
    if device.index is not None:
        raise ValueError(
            f"training.device={device} names one GPU, but {_info.world_size} processes "
            "train together and each takes cuda:LOCAL_RANK: use training.device=cuda or auto"
        )
    visible = torch.cuda.device_count()
    if _info.local_world_size > visible:
        raise ValueError(
            f"{_info.local_world_size} processes per node, but only {visible} CUDA "
            f"device(s) are visible: start at most {visible} (torchrun --nproc_per_node)"
        )
    return torch.device("cuda", _info.local_rank)


# ---------------------------------------------------------------------------- collectives
def barrier() -> None:
    if _info.enabled:
        dist.barrier()


def broadcast_object(obj: Any) -> Any:
    """Rank 0's ``obj`` on every rank (pickled; for small control data, not checkpoints)."""
    if not _info.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def all_reduce_mean(tensor: torch.Tensor) -> torch.Tensor:
    """The mean of ``tensor`` over the ranks (a new tensor)."""
    if not _info.enabled:
        return tensor
    total = tensor.detach().clone()
    dist.all_reduce(total)
    return total / _info.world_size


def _rng_state(device: torch.device) -> dict[str, Any]:
    state = {"python": random.getstate(), "numpy": np.random.get_state(),
             "torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def sync_rng_from_main(device: torch.device) -> None:
    """Give every rank rank 0's random streams (python, numpy, torch and its device's CUDA).

    The ranks draw identical random numbers for each global batch (see batch_shard), so
    their streams only part where rank 0 alone evaluates; this joins them again.
    """
    if not _info.enabled:
        return
    state = broadcast_object(_rng_state(device) if _info.is_main else None)
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], device)
