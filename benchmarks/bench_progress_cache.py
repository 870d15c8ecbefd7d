"""Seconds to compute ``pour_progress`` over a store's episodes, in one process and in worker
processes (what a dataset pays on its first load, before the cache holds the episodes).

Nothing is read from or written to the cache. Prints one JSON line per worker count, with
seconds per episode and the speed-up against one process measured in the same run.

    python benchmarks/bench_progress_cache.py --store data/sim_pouring_low_dim_v6_dart_pour.zarr
    python benchmarks/bench_progress_cache.py --store ... --episodes 8 --workers 1 2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from diffpour.common.replay_buffer import ReplayBuffer  # noqa: E402
from diffpour.common.schema import COMMAND_OFFSET  # noqa: E402
from diffpour.dataset.progress_cache import EPISODE_KEYS, store_progress  # noqa: E402
from diffpour.force.progress import ProgressConfig  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--store", required=True, help="a zarr store of demonstrations")
    parser.add_argument("--episodes", type=int, default=8, help="the store's first episodes")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()

    buffer = ReplayBuffer.open(args.store, mode="r")
    ends = np.asarray(buffer.episode_ends[: args.episodes], dtype=np.int64)
    keys = [k for k in (*EPISODE_KEYS, COMMAND_OFFSET) if k in buffer]
    arrays = {k: np.asarray(buffer[k][: int(ends[-1])]) for k in keys}
    baseline, reference = None, None
    for n_workers in args.workers:
        tic = time.perf_counter()
        values = store_progress(arrays, ends, ProgressConfig(), n_workers=n_workers)
        seconds = time.perf_counter() - tic
        baseline = baseline or seconds
        if reference is None:
            reference = values
        print(json.dumps({
            "workers": n_workers, "episodes": len(ends), "steps": int(ends[-1]),
            "seconds": round(seconds, 2), "s_per_episode": round(seconds / len(ends), 3),
            "speedup_vs_first": round(baseline / seconds, 2),
            "same_values": bool(np.array_equal(values, reference)),
        }))


if __name__ == "__main__":
    main()
