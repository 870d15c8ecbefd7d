"""A replay buffer as a LeRobot v3.0 dataset (parquet + mp4) that ``lerobot`` loads.

    python -m diffpour.dataset.lerobot_export STORE out=DIR [fps=N] [task=TEXT]
        [vcodec=libsvtav1|h264] [robot_type=NAME]

Every camera array becomes a video feature (``observation.images.<key>``), every other array
a column of the data parquet under the names of ``lerobot_format.NAMES`` (``robot_state`` ->
``observation.state``, ``joint_torque`` -> ``observation.effort``, ...); ``meta/stats.json``
holds the statistics of every feature over all frames. ``fps`` defaults to the store's rate
(LeRobot needs a whole number), ``task`` to a description of the pouring task; every episode
gets that one task. Videos are AV1 (SVT-AV1, LeRobot's default) or ``vcodec=h264``, with
LeRobot's settings (yuv420p, a key frame every 2 frames, crf 30).

The dataset is built in a hidden directory beside ``out`` and renamed to it when complete: a
failed run leaves nothing at ``out``. ``out`` must not exist yet (or be an empty directory).
Needs ``pyarrow`` and ``av``: ``pip install diffpour[lerobot]``.
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from diffpour.common.cli import parse_path_and_options, run_command
from diffpour.common.codecs import is_image_array
from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.info import recording_rate
from diffpour.dataset.lerobot_format import (
    BOOKKEEPING,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_IN_MB,
    DATA_PATH,
    EPISODES_PATH,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    VECTOR_NAMES,
    VIDEO_FILES_SIZE_IN_MB,
    VIDEO_PATH,
    ImageStats,
    LeRobotFormatError,
    chunk_file,
    fresh_output_dir,
    lerobot_name,
    stats_to_json,
    vector_stats,
)

DEFAULT_TASK = "Pour the contents of the source container into the target container."
DEFAULT_ROBOT_TYPE = "dual_kuka_iiwa7"
VCODECS = ("libsvtav1", "h264")
# LeRobot's encoder settings: a key frame every 2 frames keeps random access cheap.
_CODEC_OPTIONS = {
    "libsvtav1": {"g": "2", "crf": "30", "preset": "12"},
    "h264": {"g": "2", "crf": "30"},
}
READ_BLOCK = 64  # camera steps decoded per read
OPTIONS = ("out", "fps", "task", "vcodec", "robot_type")


def export_lerobot(
    store: str | os.PathLike,
    out: str | os.PathLike,
    fps: int | None = None,
    task: str = DEFAULT_TASK,
    vcodec: str = "libsvtav1",
    robot_type: str = DEFAULT_ROBOT_TYPE,
    progress: bool = True,
) -> dict[str, Any]:
    """Write the store at ``store`` as a LeRobot v3.0 dataset at ``out``; what was written
    (path, episodes, frames, fps, features, seconds). A request the store cannot serve raises
    LeRobotFormatError (a ValueError) before anything is written."""
    started = time.perf_counter()
    buffer = ReplayBuffer.open(store)
    if buffer.n_episodes == 0:
        raise LeRobotFormatError(f"{store}: the store has no episodes")
    fps = _resolve_fps(buffer, store, fps)
    if vcodec not in VCODECS:
        raise LeRobotFormatError(f"vcodec must be one of {', '.join(VCODECS)}, found {vcodec!r}")
    if not task:
        raise LeRobotFormatError("task= is empty; give the task's description")
    cameras, columns, features = _plan_features(buffer, store)
    out = Path(out)
    tmp = fresh_output_dir(out)
    # SVT-AV1 prints its configuration to stderr for every file unless told otherwise.
    os.environ.setdefault("SVT_LOG", "1")
    try:
        tmp.mkdir()
        _write_dataset(buffer, tmp, fps, task, vcodec, robot_type, cameras, columns, features,
                       progress)
        os.replace(tmp, out)  # also onto an empty directory
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {
        "path": str(out), "episodes": buffer.n_episodes, "frames": buffer.n_steps, "fps": fps,
        "features": list(features), "videos": [lerobot_name(k, True) for k in cameras],
        "seconds": time.perf_counter() - started,
    }


def _resolve_fps(buffer: ReplayBuffer, store, fps: int | None) -> int:
    if fps is None:
        rate = recording_rate(buffer)
        if not rate or not rate.get("hz"):
            raise LeRobotFormatError(f"{store}: the store records no rate; give fps=N")
        fps = round(rate["hz"])
        if fps <= 0 or abs(rate["hz"] - fps) > 0.01 * fps:
            raise LeRobotFormatError(
                f"{store}: its rate is {rate['hz']:.4g} Hz, LeRobot needs a whole number of "
                "frames per second; give fps=N"
            )
    if not isinstance(fps, int) or fps <= 0:
        raise LeRobotFormatError(f"fps must be a positive whole number, found {fps!r}")
    return fps


def _plan_features(buffer: ReplayBuffer, store) -> tuple[list[str], list[str], dict]:
    """The camera keys, the column keys and LeRobot's feature description of each (bookkeeping
    columns last, as LeRobot orders them); refuses what LeRobot cannot hold."""
    cameras, columns, features = [], [], {}
    for key in buffer.keys():
        view = buffer[key]
        camera = is_image_array(view.shape, view.dtype)
        name = lerobot_name(key, camera)
        if name in BOOKKEEPING or name in features:
            raise LeRobotFormatError(
                f"{store}: data/{key} would be the LeRobot feature {name!r}, which is taken "
                f"({'a LeRobot column' if name in BOOKKEEPING else 'by another key'})"
            )
        if camera:
            height, width, channels = view.shape[1:]
            if channels != 3 or height % 2 or width % 2:
                raise LeRobotFormatError(
                    f"{store}: data/{key} has {height}x{width}x{channels} frames; the videos "
                    "need 3 channels and an even height and width"
                )
            cameras.append(key)
            features[name] = {
                "dtype": "video", "shape": [height, width, channels],
                "names": ["height", "width", "channels"], "info": None,
            }
            continue
        if view.ndim > 2 or not (np.issubdtype(view.dtype, np.number) or view.dtype == bool):
            raise LeRobotFormatError(
                f"{store}: data/{key} is {view.dtype} {tuple(view.shape)}; LeRobot columns here "
                "are numbers of shape (T,) or (T, D)"
            )
        size = view.shape[1] if view.ndim == 2 else 1
        names = VECTOR_NAMES.get(key)
        columns.append(key)
        features[name] = {
            "dtype": view.dtype.name, "shape": [size],
            "names": names if names and len(names) == size else None,
        }
    features.update(copy.deepcopy(BOOKKEEPING))
    return cameras, columns, features


# ------------------------------------------------------------------------------- writing
def _write_dataset(buffer, root: Path, fps, task, vcodec, robot_type, cameras, columns,
                   features, progress) -> None:
    data = _ParquetSeries(root, DATA_PATH, DATA_FILES_SIZE_IN_MB)
    videos = {key: _VideoSeries(root, lerobot_name(key, True), buffer[key].shape[1:3], fps,
                                vcodec) for key in cameras}
    values = {lerobot_name(key, False): np.asarray(buffer[key][:]) for key in columns}  # small
    rows, tables = [], []
    bar = tqdm(range(buffer.n_episodes), desc="export to LeRobot", unit="episode",
               disable=None if progress else True)
    pool = ThreadPoolExecutor(max_workers=max(1, len(cameras)))
    try:
        for episode in bar:
            steps = buffer.episode_slice(episode)
            table = {name: v[steps] for name, v in values.items()}
            table.update(_bookkeeping(episode, steps, fps))
            row = {
                "episode_index": episode, "tasks": [task], "length": steps.stop - steps.start,
                **_prefixed("data", data.write(pa.table({k: _arrow(v) for k, v in table.items()}))),
                "dataset_from_index": steps.start, "dataset_to_index": steps.stop,
            }
            stats = {name: vector_stats(v) for name, v in table.items()}
            # One thread per camera: the cameras encode side by side where cores are free.
            encoded = {key: pool.submit(series.write, _frames(buffer, key, steps))
                       for key, series in videos.items()}
            for key, series in videos.items():
                location, stats[series.feature] = encoded[key].result()
                row.update(_prefixed(f"videos/{series.feature}", location))
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            row.update({f"stats/{name}/{k}": np.asarray(v).tolist()
                        for name, s in stats.items() for k, v in s.items()})
            rows.append(row)
            tables.append(table)
    finally:  # a file is complete only once closed (also those a failure then discards)
        pool.shutdown(cancel_futures=True)
        data.close()
        for series in videos.values():
            series.close()

    stats = {name: vector_stats(np.concatenate([t[name] for t in tables])) for name in tables[0]}
    for series in videos.values():
        stats[series.feature] = series.images.result()
        features[series.feature]["info"] = series.info()
    _write_parquet(root / EPISODES_PATH.format(**chunk_file(0)), pa.Table.from_pylist(rows))
    _write_tasks(root / TASKS_PATH, [task])
    _write_json(root / STATS_PATH, stats_to_json(stats))
    _write_json(root / INFO_PATH, {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": buffer.n_episodes,
        "total_frames": buffer.n_steps,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": fps,
        "splits": {"train": f"0:{buffer.n_episodes}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if cameras else None,
        "features": features,
    })


def _bookkeeping(episode: int, steps: slice, fps: int) -> dict[str, np.ndarray]:
    """LeRobot's own columns of an episode's rows (one task: task_index 0)."""
    length = steps.stop - steps.start
    return {
        "timestamp": (np.arange(length) / fps).astype(np.float32),
        "frame_index": np.arange(length, dtype=np.int64),
        "episode_index": np.full(length, episode, dtype=np.int64),
        "index": np.arange(steps.start, steps.stop, dtype=np.int64),
        "task_index": np.zeros(length, dtype=np.int64),
    }


def _prefixed(prefix: str, location: Mapping[str, Any]) -> dict[str, Any]:
    return {f"{prefix}/{k}": v for k, v in location.items()}


def _frames(buffer: ReplayBuffer, key: str, steps: slice):
    """An episode's frames of camera ``key`` in blocks (the store decodes JPEG per read)."""
    for start in range(steps.start, steps.stop, READ_BLOCK):
        yield buffer[key][start:min(start + READ_BLOCK, steps.stop)]


def _arrow(values: np.ndarray):
    """A column as LeRobot's ``datasets`` features type it: a scalar, or a fixed-size list."""
    values = np.ascontiguousarray(values)
    if values.ndim == 1:
        return pa.array(values)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.ravel()), values.shape[1])


def _write_parquet(path: Path, table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes a frame indexed by the task text (LeRobot reads
    it with pandas and looks a task up by its index), without needing pandas."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    _write_parquet(path, table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}))


def _write_json(path: Path, payload: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=4))


class _ParquetSeries:
    """Tables appended to ``data/chunk-*/file-*.parquet``, a new file once one is full."""

    def __init__(self, root: Path, template: str, limit_mb: float):
        self.root, self.template, self.limit = root, template, limit_mb * 2**20
        self.n, self.writer, self.path = 0, None, None

    def write(self, table) -> dict[str, int]:
        if self.writer is not None and self.path.stat().st_size >= self.limit:
            self.close()
            self.n += 1
        if self.writer is None:
            self.path = self.root / self.template.format(**chunk_file(self.n))
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(self.path, table.schema, compression="snappy")
        self.writer.write_table(table)
        return chunk_file(self.n)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class _VideoSeries:
    """One camera's episodes encoded one after the other into ``videos/<feature>/...mp4``,
    a new file once one is full; frame ``i`` of a file shows at ``i / fps`` seconds."""

    def __init__(self, root: Path, feature: str, size: tuple[int, int], fps: int, vcodec: str):
        self.root, self.feature, self.size, self.fps, self.vcodec = root, feature, size, fps, vcodec
        self.limit = VIDEO_FILES_SIZE_IN_MB * 2**20
        self.n, self.container, self.stream, self.path = 0, None, None, None
        self.frames = self.bytes = 0
        self.first_path = None
        self.images = ImageStats(3)  # of every frame written

    def write(self, blocks) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Encode an episode's frames (an iterable of (N, H, W, 3) uint8 blocks); where they
        went and their statistics."""
        if self.container is not None and self.bytes >= self.limit:
            self.close()
            self.n += 1
        if self.container is None:
            self._open()
        start = self.frames
        stats = ImageStats(3)
        for block in blocks:
            stats.update(block)
            for image in block:
                frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                frame.pts, frame.time_base = self.frames, Fraction(1, self.fps)
                self._mux(self.stream.encode(frame))
                self.frames += 1
        self.images.merge(stats)
        location = {**chunk_file(self.n), "from_timestamp": start / self.fps,
                    "to_timestamp": self.frames / self.fps}
        return location, stats.result()

    def _open(self) -> None:
        self.path = self.root / VIDEO_PATH.format(video_key=self.feature, **chunk_file(self.n))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.first_path = self.first_path or self.path
        self.container = av.open(str(self.path), "w")
        self.stream = self.container.add_stream(self.vcodec, rate=self.fps,
                                                options=_CODEC_OPTIONS[self.vcodec])
        self.stream.height, self.stream.width = self.size
        self.stream.pix_fmt = "yuv420p"
        self.frames = self.bytes = 0

    def _mux(self, packets) -> None:
        # Counted here: the encoder holds frames back, so the file lags behind.
        self.bytes += sum(p.size for p in packets)
        self.container.mux(packets)

    def close(self) -> None:
        if self.container is not None:
            self._mux(self.stream.encode())  # flush the encoder
            self.container.close()
            self.container = None

    def info(self) -> dict[str, Any]:
        """The ``info`` of the feature, read back from the first file as LeRobot does."""
        with av.open(str(self.first_path)) as container:
            stream = container.streams.video[0]
            return {
                "video.height": stream.height, "video.width": stream.width,
                "video.codec": stream.codec.canonical_name, "video.pix_fmt": stream.pix_fmt,
                "video.is_depth_map": False, "video.fps": self.fps, "video.channels": 3,
                "has_audio": False,
            }


# ------------------------------------------------------------------------------ command line
def _export_command(argv: list[str]) -> str:
    store, options, _ = parse_path_and_options(argv, OPTIONS)
    if "out" not in options:
        raise LeRobotFormatError("give the output directory: out=DIR")
    if "fps" in options:
        try:
            options["fps"] = int(options["fps"])
        except ValueError:
            raise LeRobotFormatError(
                f"fps must be a whole number, found {options['fps']!r}") from None
    written = export_lerobot(store, **options)
    rate = written["frames"] / written["seconds"] if written["seconds"] > 0 else math.inf
    return (f"wrote {written['path']}: {written['episodes']} episodes, {written['frames']} "
            f"frames at {written['fps']} fps, {len(written['videos'])} videos "
            f"({written['seconds']:.1f} s, {rate:.0f} frames/s)")


def main(argv: list[str] | None = None) -> int:
    return run_command("lerobot_export", __doc__, argv, _export_command)


if __name__ == "__main__":
    sys.exit(main())
