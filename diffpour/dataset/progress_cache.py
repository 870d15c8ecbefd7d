"""``pour_progress`` over every episode of a store, each on its own, kept on disk.

The tracker costs about 8 ms per step (both arms), minutes for a 100-episode store, so with a
``cache_dir`` each episode's values are kept in a file named by a hash of everything they
depend on: the episode's ``robot_state``, ``joint_torque``, ``action`` (and the
``command_offset`` of a perturbed demonstration), the settings, the
arms' tools and the estimate's version (:data:`~diffpour.force.progress.PROGRESS_VERSION`).
A changed episode, setting or estimate reads another file; a topped-up store computes only
its new episodes. Files no longer used are never read again: delete the directory to free
them.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
from collections.abc import Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from diffpour.common.atomic_write import atomic_open
from diffpour.common.config import to_plain
from diffpour.common.schema import ACTION, COMMAND_OFFSET
from diffpour.dataset.progress_obs import (
    PROGRESS_KEY,
    PROGRESS_SHAPE,
    STORE_INPUTS,
    episode_progress,
)
from diffpour.force.gravity import DualArmModel
from diffpour.force.progress import PROGRESS_VERSION, ProgressConfig

EPISODE_KEYS = (*STORE_INPUTS, ACTION)


def episode_digest(episode: Mapping[str, np.ndarray], settings: Mapping[str, Any]) -> str:
    """A hash of an episode's inputs and of the settings (plain values) it is computed with."""
    digest = hashlib.sha256(json.dumps({"version": PROGRESS_VERSION, **settings},
                                       sort_keys=True).encode())
    for key in (*EPISODE_KEYS, COMMAND_OFFSET):
        if key not in episode:  # only perturbed demonstrations have an offset
            continue
        values = np.ascontiguousarray(episode[key])
        digest.update(f"{key}{values.dtype}{values.shape}".encode())
        digest.update(values.tobytes())
    return digest.hexdigest()


def _cached(path: Path, n_steps: int) -> np.ndarray | None:
    """The values kept at ``path``, or None (absent, or not an episode's values)."""
    try:
        values = np.load(path)
    except (OSError, ValueError):
        return None
    return values if values.shape == (n_steps, *PROGRESS_SHAPE) else None


def store_progress(arrays: Mapping[str, np.ndarray], episode_ends: np.ndarray,
                   cfg: ProgressConfig, model: DualArmModel | None = None,
                   model_settings: Mapping[str, Any] | None = None,
                   cache_dir: str | os.PathLike | None = None, n_workers: int = 1) -> np.ndarray:
    """(N, 3) for the N steps of ``arrays`` (``robot_state``, ``joint_torque``, ``action``),
    episode by episode as ``episode_ends`` (exclusive ends) cuts them.

    ``model_settings``: plain values that describe ``model`` (the tools on its flanges), for
    the names of the files kept in ``cache_dir`` (None: nothing kept). ``n_workers`` > 1
    computes the episodes not kept yet in that many processes; each is kept as it arrives."""
    missing = [key for key in EPISODE_KEYS if key not in arrays]
    if missing:
        raise ValueError(f"{PROGRESS_KEY} is computed from {list(EPISODE_KEYS)}; missing "
                         f"{missing}")
    if int(n_workers) < 1:
        raise ValueError(f"{PROGRESS_KEY}: n_workers must be >= 1, found {n_workers}")
    ends = np.asarray(episode_ends, dtype=np.int64)
    out = np.empty((int(ends[-1]) if len(ends) else 0, *PROGRESS_SHAPE), dtype=np.float32)
    settings = {"progress": cfg.to_dict(), "model": to_plain(model_settings)}
    starts = np.concatenate([[0], ends])[:-1]
    todo = []  # (start, end, episode, cache file) of the episodes not kept yet
    for start, end in zip(starts, ends, strict=True):
        episode = {key: arrays[key][start:end] for key in (*EPISODE_KEYS, COMMAND_OFFSET)
                   if key in arrays}
        path = None
        if cache_dir is not None:
            path = Path(cache_dir) / f"{episode_digest(episode, settings)}.npy"
            values = _cached(path, end - start)
            if values is not None:
                out[start:end] = values
                continue
        todo.append((start, end, episode, path))
    bar = tqdm(total=len(todo), desc=PROGRESS_KEY, unit="episode", leave=False)
    for (start, end, _, path), values in zip(
            todo, _computed([t[2] for t in todo], cfg, model, int(n_workers)), strict=True):
        out[start:end] = values
        if path is not None:
            with atomic_open(path, "wb") as f:
                np.save(f, values)
        bar.update(1)
    bar.close()
    return out


def _computed(episodes: list[dict], cfg: ProgressConfig, model: DualArmModel | None,
              n_workers: int) -> Iterator[np.ndarray]:
    """Each episode's values, in order: here, or in ``n_workers`` processes."""
    n_workers = min(n_workers, len(episodes))
    if n_workers <= 1:
        yield from (episode_progress(episode, cfg, model) for episode in episodes)
        return
    # spawn, as the collector: a forked process would inherit the trainer's torch threads.
    # The settings and the arms' model reach each worker once, not with every episode.
    with ProcessPoolExecutor(n_workers, mp_context=mp.get_context("spawn"),
                             initializer=_init_worker, initargs=(cfg, model)) as pool:
        yield from pool.map(_worker_progress, episodes)


_worker_args: tuple[ProgressConfig, DualArmModel | None] | None = None


def _init_worker(cfg: ProgressConfig, model: DualArmModel | None) -> None:
    global _worker_args
    _worker_args = (cfg, model)


def _worker_progress(episode: dict) -> np.ndarray:
    return episode_progress(episode, *_worker_args)
