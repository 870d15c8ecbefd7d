"""Align recorded streams onto one fixed-rate clock by their timestamps."""

from collections.abc import Mapping

import numpy as np


class SyncGapError(ValueError):
    """A stream has no sample close enough to some tick of the target clock."""


def target_clock(stamps_by_stream: Mapping[str, np.ndarray], rate_hz: float) -> np.ndarray:
    """Ticks (int64 ns) at ``rate_hz`` over the time every stream covers.

    The clock starts at the latest first sample and ends at or before the earliest last
    sample, so each tick lies inside every stream's recorded span.
    """
    if rate_hz <= 0:
        raise ValueError(f"rate_hz: expected a positive rate, found {rate_hz}")
    empty = [name for name, stamps in stamps_by_stream.items() if len(stamps) == 0]
    if empty:
        raise SyncGapError(f"no messages on {', '.join(empty)}")
    start = max(int(np.min(stamps)) for stamps in stamps_by_stream.values())
    stop = min(int(np.max(stamps)) for stamps in stamps_by_stream.values())
    if stop < start:
        raise SyncGapError(
            f"the streams do not overlap in time (latest start {start} ns > earliest end {stop} ns)"
        )
    period_ns = 1e9 / rate_hz
    n_ticks = int(np.floor((stop - start) / period_ns + 1e-9)) + 1
    return start + np.round(np.arange(n_ticks) * period_ns).astype(np.int64)


def nearest_indices(
    stamps: np.ndarray, ticks: np.ndarray, max_gap_s: float | None, stream: str
) -> np.ndarray:
    """Index of the sample nearest to each tick; raise if one lies further than ``max_gap_s``.

    ``stamps`` must be sorted ascending (int64 ns).
    """
    if len(stamps) == 1:
        indices = np.zeros(len(ticks), dtype=np.int64)
    else:
        right = np.clip(np.searchsorted(stamps, ticks, side="left"), 1, len(stamps) - 1)
        left = right - 1
        pick_left = np.abs(ticks - stamps[left]) <= np.abs(stamps[right] - ticks)
        indices = np.where(pick_left, left, right)
    _check_gap(stamps, ticks, indices, max_gap_s, stream)
    return indices


def previous_indices(
    stamps: np.ndarray, ticks: np.ndarray, max_gap_s: float | None, stream: str
) -> np.ndarray:
    """Index of the latest sample at or before each tick (zero-order hold).

    Ticks before the first sample take the first sample.
    """
    indices = np.clip(np.searchsorted(stamps, ticks, side="right") - 1, 0, len(stamps) - 1)
    _check_gap(stamps, ticks, indices, max_gap_s, stream)
    return indices


def _check_gap(
    stamps: np.ndarray,
    ticks: np.ndarray,
    indices: np.ndarray,
    max_gap_s: float | None,
    stream: str,
) -> None:
    if max_gap_s is None:
        return
    gaps = np.abs(stamps[indices] - ticks)
    worst = int(np.argmax(gaps))
    if gaps[worst] > max_gap_s * 1e9:
        raise SyncGapError(
            f"{stream}: no sample within max_gap_s={max_gap_s} s of tick {worst} "
            f"(t = {(ticks[worst] - ticks[0]) / 1e9:.3f} s into the episode); "
            f"nearest is {gaps[worst] / 1e9:.3f} s away"
        )
