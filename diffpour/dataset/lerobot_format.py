"""The LeRobot v3.0 dataset layout, as `lerobot`'s ``LeRobotDataset`` (0.4.x) reads it.

A dataset is a directory::

    meta/info.json                              version, fps, features, path templates, totals
    meta/stats.json                             per feature: min max mean std count q01..q99
    meta/tasks.parquet                          task text (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet    one row per episode: its rows, files, times
    data/chunk-000/file-000.parquet             one row per frame, every non-video feature
    videos/<feature>/chunk-000/file-000.mp4     the frames of consecutive episodes

Episodes follow each other in the data and video files; ``dataset_from_index`` /
``dataset_to_index`` give an episode's rows, ``videos/<feature>/from_timestamp`` where its
frames start in the mp4. A file holds up to ~100 MB (data) or ~200 MB (video) before the next
one starts; ``chunk-NNN`` folders hold 1000 files each.

Names: diffpour's keys map to LeRobot's conventions (``NAMES``, cameras under
``observation.images.``); other keys keep their name. ``timestamp`` is LeRobot's own column
(seconds from the episode's start, which the video lookup relies on), so a store's recorded
``timestamp`` travels as ``recorded_timestamp``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from diffpour.common import schema

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
_CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = "meta/episodes/" + _CHUNK_FILE + ".parquet"
DATA_PATH = "data/" + _CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + _CHUNK_FILE + ".mp4"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # stored as q01, q10, q50, q90, q99

# Columns every LeRobot dataset has, after its own features.
BOOKKEEPING = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

CAMERA_PREFIX = "observation.images."
# diffpour key -> LeRobot feature. LeRobot feeds every ``observation.*`` feature to a policy,
# so only observations get that prefix.
NAMES = {
    schema.ROBOT_STATE: "observation.state",
    schema.JOINT_TORQUE: "observation.effort",  # ALOHA's name for the measured joint torque
    schema.EXTERNAL_TORQUE: "observation.external_torque",
    schema.EE_WRENCH: "observation.ee_wrench",
    schema.ACTION: "action",
    schema.TIMESTAMP: "recorded_timestamp",
}
# The per-dimension names LeRobot shows for diffpour's vectors.
VECTOR_NAMES = {
    schema.ROBOT_STATE: list(schema.ROBOT_STATE_NAMES),
    schema.ACTION: list(schema.ACTION_NAMES),
    schema.JOINT_TORQUE: list(schema.TORQUE_NAMES),
    schema.EXTERNAL_TORQUE: list(schema.TORQUE_NAMES),
    schema.EE_WRENCH: [f"{arm}_{c}" for arm in schema.ARMS
                       for c in ("fx", "fy", "fz", "tx", "ty", "tz")],
}


class LeRobotFormatError(ValueError):
    """A request that cannot be served: a bad option, a dataset that is not LeRobot v3, a
    missing feature or file. The message names it."""


def lerobot_name(key: str, is_camera: bool) -> str:
    """The LeRobot feature a diffpour key is exported as."""
    return CAMERA_PREFIX + key if is_camera else NAMES.get(key, key)


def diffpour_name(feature: str) -> str:
    """The diffpour key a LeRobot feature is imported as (the inverse of ``lerobot_name``)."""
    inverse = {v: k for k, v in NAMES.items()}
    if feature in inverse:
        return inverse[feature]
    if feature.startswith(CAMERA_PREFIX):
        return feature[len(CAMERA_PREFIX):]
    return feature.removeprefix("observation.")


def chunk_file(n: int) -> dict[str, int]:
    """The chunk and file index of the ``n``-th file of a series."""
    chunk, file = divmod(n, CHUNKS_SIZE)
    return {"chunk_index": chunk, "file_index": file}


def read_info(root: str | os.PathLike) -> dict[str, Any]:
    """``meta/info.json`` of the dataset at ``root``, refused unless it is LeRobot v3."""
    root = Path(root)
    path = root / INFO_PATH
    if not path.is_file():
        what = "no directory" if not root.is_dir() else f"no {INFO_PATH}"
        raise LeRobotFormatError(f"{root}: not a LeRobot dataset ({what})")
    info = json.loads(path.read_text())
    version = str(info.get("codebase_version", "unknown"))
    if not version.startswith("v3."):
        raise LeRobotFormatError(
            f"{root}: LeRobot dataset of codebase_version {version}, this reads v3.x "
            "(lerobot converts v2.1 datasets with lerobot.datasets.v30.convert_dataset_v21_to_v30)"
        )
    return info


# ----------------------------------------------------------------------------------- stats
def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's statistics of a (N, ...) array over its first axis (a (N,) array counts as
    (N, 1))."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    stats = {
        "min": values.min(axis=0),
        "max": values.max(axis=0),
        "mean": values.mean(axis=0),
        "std": values.std(axis=0),
        "count": np.array([len(values)]),
    }
    for q, value in zip(QUANTILES, np.quantile(values, QUANTILES, axis=0), strict=True):
        stats[_quantile_key(q)] = value
    return stats


class ImageStats:
    """LeRobot's statistics of camera frames, per channel and scaled to [0, 1], shape
    (C, 1, 1). Exact: uint8 pixels are counted in 256 bins per channel."""

    def __init__(self, channels: int):
        self.hist = np.zeros((channels, 256), dtype=np.int64)
        self.frames = 0

    def update(self, frames: np.ndarray) -> None:
        """Count a (N, H, W, C) uint8 block of frames."""
        for c in range(self.hist.shape[0]):
            self.hist[c] += np.bincount(frames[..., c].ravel(), minlength=256)
        self.frames += len(frames)

    def merge(self, other: ImageStats) -> None:
        self.hist += other.hist
        self.frames += other.frames

    def result(self) -> dict[str, np.ndarray]:
        levels = np.arange(256) / 255.0
        n = self.hist.sum(axis=1)
        mean = self.hist @ levels / n
        std = np.sqrt(np.maximum(self.hist @ levels**2 / n - mean**2, 0.0))
        cdf = np.cumsum(self.hist, axis=1)

        def level(fraction: float) -> np.ndarray:  # the first level the share reaches
            return np.array([np.searchsorted(cdf[c], fraction * n[c]) for c in range(len(n))])

        stats = {
            "min": np.argmax(self.hist > 0, axis=1) / 255.0,  # the first non-empty bin
            "max": (255 - np.argmax(self.hist[:, ::-1] > 0, axis=1)) / 255.0,
            "mean": mean,
            "std": std,
        }
        stats.update({_quantile_key(q): level(q) / 255.0 for q in QUANTILES})
        out = {k: v.reshape(-1, 1, 1) for k, v in stats.items()}
        out["count"] = np.array([self.frames])
        return out


def _quantile_key(q: float) -> str:
    return f"q{round(q * 100):02d}"


def stats_to_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    return {key: {k: np.asarray(v).tolist() for k, v in s.items()} for key, s in stats.items()}


# ------------------------------------------------------------------------- command lines
def fresh_output_dir(out: Path) -> Path:
    """The hidden directory a new output is built in, beside ``out``, renamed to it when
    complete (so a failed run leaves nothing at ``out``)."""
    if out.exists() and not (out.is_dir() and not any(out.iterdir())):
        raise LeRobotFormatError(f"{out}: already exists; give a new out= path")
    if not out.parent.is_dir():
        raise LeRobotFormatError(f"{out}: no directory {out.parent}")
    return out.with_name(f".{out.name}.{os.getpid()}.partial")
