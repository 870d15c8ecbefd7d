"""Per-rank batches of the global batches that a single process would train on.

The global order is that of ``sampler``: a ``RandomSampler`` with the loader's generator
(reseeded every epoch by the workspace, so the order depends only on seed and epoch) or a
``SequentialSampler``. It is cut into global batches of ``batch_size * world_size``, and
each rank takes a contiguous block of every global batch (sizes differ by at most one in a
short last batch). Since the DataLoader draws from its generator in the same order as it
does for its own ``shuffle=True`` sampler, one process with ``batch_size * world_size``
sees exactly the union of the ranks' batches, in the same order.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

from torch.utils.data import Sampler

from diffpour.common.batch_shard import Shard


def split_rows(total: int, rank: int, world_size: int) -> Shard:
    """This rank's block of a global batch of ``total`` samples."""
    base, extra = divmod(total, world_size)
    lo = rank * base + min(rank, extra)
    hi = lo + base + (1 if rank < extra else 0)
    if hi == lo:  # fewer samples than ranks: take part with row 0, weighted 0
        return Shard(0, 1, total, 0.0)
    return Shard(lo, hi, total, (hi - lo) * world_size / total)


class RankBatchSampler(Sampler[list[int]]):
    """Yields this rank's indices of every global batch; ``shards`` (set when an epoch's
    iteration starts) says which rows of its global batch each of them is, and
    ``global_batches`` the whole batches."""

    def __init__(
        self, sampler, batch_size: int, rank: int, world_size: int, drop_last: bool = False
    ):
        if batch_size < 1:
            raise ValueError(f"dataloader.batch_size must be >= 1, found {batch_size}")
        self.sampler = sampler
        self.global_batch_size = batch_size * world_size
        self.rank = rank
        self.world_size = world_size
        self.drop_last = drop_last
        self.shards: list[Shard] = []
        self.global_batches: list[list[int]] = []

    def __len__(self) -> int:
        n = len(self.sampler)
        if self.drop_last:
            return n // self.global_batch_size
        return math.ceil(n / self.global_batch_size)

    def __iter__(self) -> Iterator[list[int]]:
        # A generator: the order is drawn at the first batch, after the DataLoader's own
        # draw from the generator, exactly as a single process's sampler draws it.
        order = list(self.sampler)
        size = self.global_batch_size
        batches = [order[i : i + size] for i in range(0, len(order), size)]
        if self.drop_last and batches and len(batches[-1]) < size:
            batches.pop()
        self.global_batches = batches
        self.shards = [split_rows(len(b), self.rank, self.world_size) for b in batches]
        for batch, shard in zip(batches, self.shards, strict=True):
            yield batch[shard.lo : shard.hi]
