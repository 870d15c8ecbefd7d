"""A LeRobot v3.0 dataset (parquet + mp4) as a replay buffer.

    python -m diffpour.dataset.lerobot_import DIR out=STORE [mapping=NAME|FILE.yaml]
        [map.<feature>=<key> ...]

Which LeRobot feature becomes which ``data/<key>`` array is a mapping, feature -> key:

- without ``mapping=``, every feature of the dataset, under the name it had before
  ``python -m diffpour.dataset.lerobot_export`` renamed it (``observation.state`` ->
  ``robot_state``, ``observation.effort`` -> ``joint_torque``, ``observation.images.X`` -> X,
  other ``observation.X`` -> X): a dataset exported by diffpour comes back as it was;
- ``mapping=aloha`` (``conf/lerobot_mapping/aloha.yaml``) or ``mapping=FILE.yaml``: only the
  features that file lists;
- ``map.<feature>=<key>`` adds or renames one, ``map.<feature>=`` leaves one out.

LeRobot's own columns (``frame_index``, ``index``, ...) are not imported; its ``timestamp``
becomes ``data/timestamp`` (float64) unless a mapped feature already is ``timestamp``. Video
frames are decoded with PyAV at their rows' timestamps.

A feature the mapping names but the dataset lacks, or arrays that do not fit an existing
store, stop the import with one line (exit code 2) before anything is written. A new store is
built beside ``out`` and renamed to it when complete; into an existing store the episodes are
appended, and an import that fails part-way takes its episodes out again, so the store stays
as it was. Needs ``pyarrow`` and ``av``: ``pip install diffpour[lerobot]``.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import yaml
from tqdm import tqdm

from diffpour.common.cli import parse_path_and_options, run_command
from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.lerobot_format import (
    BOOKKEEPING,
    EPISODES_PATH,
    TASKS_PATH,
    LeRobotFormatError,
    diffpour_name,
    fresh_output_dir,
    read_info,
)

MAPPINGS_DIR = Path(__file__).resolve().parents[2] / "conf" / "lerobot_mapping"
OPTIONS = ("out", "mapping")
IMPORT_KEY = "lerobot_import"  # store attribute: one record per import


# ---------------------------------------------------------------------------------- mapping
def load_mapping(name: str) -> dict[str, str]:
    """A mapping file: ``conf/lerobot_mapping/<name>.yaml`` or a path to a YAML file."""
    path = Path(name)
    if path.suffix not in (".yaml", ".yml"):
        path = MAPPINGS_DIR / f"{name}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in MAPPINGS_DIR.glob("*.yaml"))
            raise LeRobotFormatError(
                f"mapping={name}: no such mapping; known: {', '.join(known)} (or a FILE.yaml)")
    if not path.is_file():
        raise LeRobotFormatError(f"mapping={name}: no file {path}")
    loaded = yaml.safe_load(path.read_text()) or {}
    if not isinstance(loaded, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in loaded.items()):
        raise LeRobotFormatError(f"{path}: expected lines 'feature: key', found {loaded!r}")
    return loaded


def resolve_mapping(
    features: Mapping[str, Any],
    mapping: Mapping[str, str] | None = None,
    overrides: Mapping[str, str] | None = None,
    where: str = "the dataset",
) -> dict[str, str]:
    """Feature -> key: ``mapping`` (default: every feature of the dataset under its diffpour
    name) updated by ``overrides`` (an empty key leaves that feature out), plus ``timestamp``.
    A mapped feature the dataset lacks, or two features to one key, are refused."""
    if mapping is None:
        mapping = {f: diffpour_name(f) for f in features if f not in BOOKKEEPING}
    resolved = {**mapping, **(overrides or {})}
    resolved = {f: key for f, key in resolved.items() if key}
    missing = [f for f in resolved if f not in features]
    if missing:
        raise LeRobotFormatError(
            f"{where} has no feature {', '.join(map(repr, missing))} (mapped to "
            f"{', '.join(resolved[f] for f in missing)}); its features: {', '.join(features)}"
        )
    keys = list(resolved.values())
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise LeRobotFormatError(f"mapping: several features map to {', '.join(twice)}")
    bad = [k for k in keys if "/" in k or k.startswith(".")]
    if bad:  # a key is an array name in data/
        raise LeRobotFormatError(f"mapping: {', '.join(bad)} cannot name an array")
    if "timestamp" not in keys and "timestamp" in features:
        resolved["timestamp"] = "timestamp"
    return resolved


def _array_spec(name: str, feature: Mapping[str, Any]) -> tuple[np.dtype, tuple[int, ...]]:
    """The dtype and per-step shape of the array a feature becomes."""
    shape = tuple(int(n) for n in feature["shape"])
    if feature["dtype"] in ("video", "image"):
        names = list(feature.get("names") or [])
        if names[:1] == ["channels"]:  # some datasets describe frames channel-first
            shape = shape[1:] + shape[:1]
        return np.dtype(np.uint8), shape
    if len(shape) > 1:
        raise LeRobotFormatError(f"feature {name!r} of shape {shape}: only vectors are imported")
    return np.dtype(feature["dtype"]), () if shape == (1,) else shape


# ------------------------------------------------------------------------------- importing
def import_lerobot(
    root: str | os.PathLike,
    out: str | os.PathLike,
    mapping: Mapping[str, str] | None = None,
    overrides: Mapping[str, str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Import the LeRobot v3 dataset at ``root`` into the store at ``out`` (created, or
    appended to); what was done (path, episodes, frames, keys, seconds). Bad input raises
    LeRobotFormatError (a ValueError) before anything is written."""
    started = time.perf_counter()
    root, out = Path(root), Path(out)
    info = read_info(root)
    features = info["features"]
    resolved = resolve_mapping(features, mapping, overrides, where=str(root))
    specs = {key: _array_spec(f, features[f]) for f, key in resolved.items()}
    if "timestamp" in specs:  # seconds, as float64 in the kuka_pouring schema
        specs["timestamp"] = (np.dtype(np.float64), specs["timestamp"][1])
    episodes = _read_episodes(root)
    reader = _EpisodeReader(root, info, resolved, specs)
    reader.check_files(episodes)

    existing = _holds_store(out)
    if existing:
        buffer = ReplayBuffer.open(out, mode="a")
        _check_fits(buffer, out, specs, info)
        tmp = None
    else:
        tmp = fresh_output_dir(out)
        buffer = ReplayBuffer.create(tmp)
    first, added = buffer.n_episodes, 0
    try:
        for row in tqdm(episodes, desc="import from LeRobot", unit="episode",
                        disable=None if progress else True):
            buffer.add_episode(reader.episode(row))
            added += 1
        record = {
            "source": str(root.resolve()), "codebase_version": info["codebase_version"],
            "robot_type": info.get("robot_type"), "fps": info["fps"], "mapping": resolved,
            "first_episode": first, "episodes": added, "tasks": reader.tasks(),
        }
        buffer.attrs[IMPORT_KEY] = [*buffer.attrs.get(IMPORT_KEY, []), record]
        buffer.attrs.setdefault("fps", info["fps"])
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        else:  # take this run's episodes out again, rows included
            for _ in range(added):
                buffer.drop_episode()
            for array in buffer.root["data"].array_values():
                array.resize((buffer.n_steps, *array.shape[1:]))
        raise
    finally:
        reader.close()
    if tmp is not None:
        os.replace(tmp, out)
    return {
        "path": str(out), "episodes": added, "frames": int(sum(r["length"] for r in episodes)),
        "keys": sorted(specs), "appended": existing, "seconds": time.perf_counter() - started,
    }


def _holds_store(path: Path) -> bool:
    return path.is_dir() and any((path / m).exists() for m in ("zarr.json", ".zgroup"))


def _check_fits(buffer: ReplayBuffer, out: Path, specs, info) -> None:
    """Refuse, before writing, episodes whose keys, dtypes or shapes differ from the store's
    (or whose rate does)."""
    if buffer.n_episodes == 0:
        return
    problems = []
    have, new = set(buffer.keys()), set(specs)
    if have != new:
        problems.append(f"the store holds {sorted(have)}, the mapping gives {sorted(new)}")
    for key in sorted(have & new):
        dtype, shape = specs[key]
        found = (buffer[key].dtype, tuple(buffer[key].shape[1:]))
        if found != (dtype, shape):
            problems.append(f"{key}: store {found[0]} {found[1]}, dataset {dtype} {shape}")
    fps = buffer.attrs.get("fps")
    if fps is not None and float(fps) != float(info["fps"]):
        problems.append(f"the store is at {fps} fps, the dataset at {info['fps']}")
    if problems:
        raise LeRobotFormatError(f"{out}: the episodes do not fit the store: "
                                 + "; ".join(problems))


def _read_episodes(root: Path) -> list[dict[str, Any]]:
    """The rows of ``meta/episodes/*/*.parquet`` (without their statistics), in order."""
    paths = sorted((root / Path(EPISODES_PATH).parents[1]).glob("*/*.parquet"))
    if not paths:
        raise LeRobotFormatError(f"{root}: no meta/episodes/chunk-*/file-*.parquet")
    rows = []
    for path in paths:
        names = pq.read_schema(path).names
        table = pq.read_table(path, columns=[n for n in names if not n.startswith("stats/")])
        rows += table.to_pylist()
    return sorted(rows, key=lambda r: r["episode_index"])


class _EpisodeReader:
    """The mapped features of one episode as arrays: columns from the data parquet files,
    frames from the videos (or the images embedded in the parquet)."""

    def __init__(self, root: Path, info: Mapping[str, Any], mapping: Mapping[str, str], specs):
        self.root, self.info, self.mapping, self.specs = root, info, mapping, specs
        self.features = info["features"]
        self.videos = {f: _VideoReader(f, info["fps"]) for f in mapping
                       if self.features[f]["dtype"] == "video"}
        self.columns = [f for f in mapping if f not in self.videos]
        self.table_path, self.table, self.episode_of_row = None, None, None
        self.task_indices: set[int] = set()

    def _data_path(self, row) -> Path:
        return self.root / self.info["data_path"].format(
            chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])

    def _video_path(self, row, feature: str) -> Path:
        return self.root / self.info["video_path"].format(
            video_key=feature, chunk_index=row[f"videos/{feature}/chunk_index"],
            file_index=row[f"videos/{feature}/file_index"])

    def check_files(self, episodes) -> None:
        """Every data and video file the episodes name is there (before anything is read)."""
        needed = {self._data_path(r) for r in episodes}
        needed |= {self._video_path(r, f) for r in episodes for f in self.videos}
        missing = sorted(str(p.relative_to(self.root)) for p in needed if not p.is_file())
        if missing:
            more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
            raise LeRobotFormatError(f"{self.root}: missing files {', '.join(missing[:5])}{more}")

    def episode(self, row: Mapping[str, Any]) -> dict[str, np.ndarray]:
        path = self._data_path(row)
        if path != self.table_path:  # episodes follow each other in a file: read it once
            wanted = {*self.columns, "episode_index", "frame_index", "timestamp", "task_index"}
            names = pq.read_schema(path).names
            self.table = pq.read_table(path, columns=[n for n in names if n in wanted])
            self.table_path = path
            self.episode_of_row = self.table["episode_index"].to_numpy()
        rows = np.flatnonzero(self.episode_of_row == row["episode_index"])
        table = self.table.take(rows)
        table = table.take(np.argsort(table["frame_index"].to_numpy(), kind="stable"))
        if table.num_rows != row["length"]:
            raise LeRobotFormatError(
                f"{path}: episode {row['episode_index']} has {table.num_rows} rows, "
                f"meta/episodes says {row['length']}")
        self.task_indices.update(int(t) for t in table["task_index"].to_numpy())
        data = {}
        for feature in self.columns:
            dtype, shape = self.specs[self.mapping[feature]]
            data[self.mapping[feature]] = _column(table[feature], dtype, shape, feature)
        times = table["timestamp"].to_numpy().astype(np.float64)
        for feature, video in self.videos.items():
            start = float(row[f"videos/{feature}/from_timestamp"])
            frames = video.frames(self._video_path(row, feature), start + times)
            expected = self.specs[self.mapping[feature]][1]
            if frames.shape[1:] != expected:
                raise LeRobotFormatError(
                    f"{feature}: the video has {frames.shape[1:]} frames, info.json says "
                    f"{expected}")
            data[self.mapping[feature]] = frames
        return data

    def tasks(self) -> list[str]:
        """The task texts the imported rows name (meta/tasks.parquet)."""
        if not (self.root / TASKS_PATH).is_file():
            return []
        table = pq.read_table(self.root / TASKS_PATH)
        text = next(n for n in table.column_names if n != "task_index")  # the pandas index
        by_index = dict(zip(table["task_index"].to_pylist(), table[text].to_pylist(),
                            strict=True))
        return [by_index[i] for i in sorted(self.task_indices) if i in by_index]

    def close(self) -> None:
        for video in self.videos.values():
            video.close()


def _column(column, dtype: np.dtype, shape: tuple[int, ...], feature: str) -> np.ndarray:
    """A parquet column as a (T, *shape) array: numbers, lists of numbers or images."""
    column = column.combine_chunks()
    if pa.types.is_struct(column.type):  # an "image" feature: encoded bytes per row
        return np.stack([_decode_image(item["bytes"], feature) for item in column.to_pylist()])
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type):
        values = column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), *shape)
    else:
        values = column.to_numpy(zero_copy_only=False)
    if values.dtype == np.float32 and dtype == np.float64:  # LeRobot's float32 timestamp
        # the decimal a float32 prints as (0.18, not 0.18000000715255737)
        return np.array([float(str(v)) for v in values.ravel()]).reshape(values.shape)
    return values.astype(dtype, copy=False)


def _decode_image(encoded: bytes | None, feature: str) -> np.ndarray:
    if encoded is None:
        raise LeRobotFormatError(f"{feature}: an image stored by path only; not supported")
    image = cv2.imdecode(np.frombuffer(encoded, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


class _VideoReader:
    """Frames of one video feature, decoded forward: episodes are read in order, so a file
    is opened once and read to its end."""

    def __init__(self, feature: str, fps: float):
        self.feature, self.tolerance = feature, 0.5 / fps  # the nearest frame, within half a step
        self.path, self.container, self.decoded, self.pending = None, None, None, None

    def frames(self, path: Path, times: np.ndarray) -> np.ndarray:
        """The frames shown at ``times`` (seconds into the file), (N, H, W, 3) uint8."""
        first, last = times.min() - self.tolerance, times.max() + self.tolerance
        if path != self.path or self.pending is None or self.pending[0] > first:
            self._open(path)  # a new file, or back to an earlier time
        window_t, window = [], []
        while self.pending is not None and self.pending[0] <= last:
            if self.pending[0] >= first:
                window_t.append(self.pending[0])
                window.append(self.pending[1])
            self.pending = next(self.decoded, None)
        if not window:
            raise LeRobotFormatError(
                f"{path}: no frame of {self.feature} between {first:.3f} and {last:.3f} s")
        window_t = np.asarray(window_t)
        nearest = np.abs(times[:, None] - window_t[None, :]).argmin(axis=1)
        off = np.abs(window_t[nearest] - times)
        if (off > self.tolerance).any():
            worst = int(off.argmax())
            raise LeRobotFormatError(
                f"{path}: no frame of {self.feature} within {self.tolerance:.3g} s of "
                f"{times[worst]:.3f} s (the nearest is {off[worst]:.3g} s away)")
        return np.stack([window[i] for i in nearest])

    def _open(self, path: Path) -> None:
        self.close()
        self.container, self.path = av.open(str(path)), path
        self.decoded = ((float(f.time), f.to_ndarray(format="rgb24"))
                        for f in self.container.decode(video=0))
        self.pending = next(self.decoded, None)

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
            self.container = None


# ------------------------------------------------------------------------------ command line
def _import_command(argv: list[str]) -> str:
    source, options, overrides = parse_path_and_options(argv, OPTIONS, prefix="map")
    if "out" not in options:
        raise LeRobotFormatError("give the output store: out=STORE")
    mapping = load_mapping(options["mapping"]) if options.get("mapping") else None
    done = import_lerobot(source, options["out"], mapping, overrides)
    verb = "appended to" if done["appended"] else "wrote"
    return (f"{verb} {done['path']}: {done['episodes']} episodes, {done['frames']} frames, "
            f"keys {', '.join(done['keys'])} ({done['seconds']:.1f} s)")


def main(argv: list[str] | None = None) -> int:
    return run_command("lerobot_import", __doc__, argv, _import_command)


if __name__ == "__main__":
    sys.exit(main())
