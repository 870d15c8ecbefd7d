"""The parts of a training step that differ when several processes train together.

Each rank trains on its block of every global batch (``RankBatchSampler``) with the random
draws a single process would make for those rows (``batch_shard``); DDP averages the
gradients, so the ranks take the optimizer step one process would take on the global batch.
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from omegaconf import DictConfig
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, RandomSampler, SequentialSampler

from diffpour.common import batch_shard, distributed
from diffpour.common.precision import autocast
from diffpour.common.rank_sampler import RankBatchSampler


class _Loss(nn.Module):
    """DDP hooks into ``forward``; a policy's training loss is ``compute_loss``."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, Any]) -> torch.Tensor:
        return self.policy.compute_loss(batch)


def rank_batch_sampler(
    dataset, cfg_loader: DictConfig, generator: torch.Generator, info: distributed.DistInfo
) -> RankBatchSampler:
    """This rank's batches; ``dataloader.batch_size`` is the batch of one rank."""
    # The sampler a DataLoader builds itself for shuffle=True: same generator, same order.
    order = (RandomSampler(dataset, generator=generator) if cfg_loader.get("shuffle", False)
             else SequentialSampler(dataset))
    return RankBatchSampler(order, int(cfg_loader.batch_size), info.rank, info.world_size,
                            drop_last=bool(cfg_loader.get("drop_last", False)))


def first_global_batch(loader: DataLoader) -> dict[str, Any]:
    """The epoch's whole first global batch (rank 0 samples actions from it, as one process
    samples from its first batch)."""
    indices = loader.batch_sampler.global_batches[0]
    return loader.collate_fn([loader.dataset[i] for i in indices])


class DataParallelStep:
    """Forward and backward of one rank's batch under DDP; returns the global batch's loss."""

    def __init__(self, policy: nn.Module, device: torch.device, mixed_precision: str):
        self.ddp = DistributedDataParallel(
            _Loss(policy), device_ids=[device.index] if device.type == "cuda" else None
        )
        self.device = device
        self.mixed_precision = mixed_precision

    def backward(
        self, batch: dict[str, Any], shard: batch_shard.Shard, accumulate: int, sync: bool
    ) -> torch.Tensor:
        """``sync=False`` for the micro-batches of an accumulation group before its last:
        their gradients stay local until the step's batch averages them all at once."""
        with self.ddp.no_sync() if not sync else contextlib.nullcontext():
            with batch_shard.drawing_for(shard), autocast(self.mixed_precision, self.device):
                loss = self.ddp(batch)
            (loss * shard.weight / accumulate).backward()
        return distributed.all_reduce_mean(loss.detach() * shard.weight)
