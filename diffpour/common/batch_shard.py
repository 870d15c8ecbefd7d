"""Random draws for one rank's part of a global batch, as one process would draw them.

Data-parallel ranks each hold a contiguous block of rows of the global batch. Inside
:func:`drawing_for`, :func:`randn` and :func:`randint` draw for the whole global batch (every
rank draws the same numbers from the same random state) and return this rank's rows, so
each sample gets the diffusion noise, timestep and crop it would get in a single process
training on the global batch. Outside it (one process) they are the plain torch calls.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Shard:
    """Rows ``[lo, hi)`` of a global batch of ``total`` samples, and this rank's loss weight.

    The weight makes the ranks' mean of weighted losses (what data-parallel gradient
    averaging computes) the mean over the global batch: ``(hi - lo) * world_size / total``,
    1 when every rank holds as many rows. A rank with no rows of a short last batch
    processes row 0 again with weight 0.
    """

    lo: int
    hi: int
    total: int
    weight: float


_active: Shard | None = None


@contextlib.contextmanager
def drawing_for(shard: Shard) -> Iterator[None]:
    global _active
    previous, _active = _active, shard
    try:
        yield
    finally:
        _active = previous


def _global_rows(n: int) -> tuple[int, slice]:
    """Leading size of the global draw and this rank's rows, for a local leading size ``n``
    (the batch, or the batch times the observation steps for per-frame draws)."""
    shard = _active
    local = shard.hi - shard.lo
    if n % local:
        raise ValueError(f"a draw of {n} rows does not fit a shard of {local} samples")
    per_sample = n // local
    return shard.total * per_sample, slice(shard.lo * per_sample, shard.hi * per_sample)


def randn(size: Sequence[int], **kwargs) -> torch.Tensor:
    if _active is None:
        return torch.randn(size, **kwargs)
    total, rows = _global_rows(size[0])
    return torch.randn((total, *size[1:]), **kwargs)[rows]


def randint(low: int, high: int, size: Sequence[int], **kwargs) -> torch.Tensor:
    if _active is None:
        return torch.randint(low, high, size, **kwargs)
    total, rows = _global_rows(size[0])
    return torch.randint(low, high, (total, *size[1:]), **kwargs)[rows]
