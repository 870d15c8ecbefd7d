"""Zarr replay buffer: episodes concatenated over time, cut by ``meta/episode_ends``.

Layout (the diffusion_policy layout, so its datasets open unchanged)::

    <root>/data/<key>          (T, ...) arrays, one per stream
    <root>/meta/episode_ends   int64 (E,), exclusive end index of every episode

New stores are written in zarr format 2: zarr-python 3 and the zarr 2 that
diffusion_policy pins both read them, and numcodecs / imagecodecs codecs (JPEG frames)
can be used directly. Format-3 stores open too.

Crash safety: ``meta/episode_ends`` is the commit point. ``add_episode`` first grows and
fills every data array, then appends the new end. A writer killed in between leaves data
arrays longer than ``episode_ends[-1]`` (and possibly a trailing fill value in
``episode_ends``); readers only see committed steps and the next ``add_episode``
overwrites the leftovers. Each chunk / metadata file is replaced atomically by the store.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Iterable, Mapping, MutableMapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from numcodecs.compat import ensure_bytes
from tqdm import tqdm
from zarr.core.buffer import default_buffer_prototype
from zarr.core.common import concurrent_map
from zarr.core.sync import sync
from zarr.storage import LocalStore, MemoryStore, ZipStore

from diffpour.common.codecs import (
    UNKNOWN_CODEC_ERRORS,
    MissingCodecError,
    default_chunks,
    default_compressor,
    missing_codec_fix,
    register_codecs,
    unknown_codec_name,
)

_UNSET = object()
_EPISODE_ENDS_CHUNK = 4096
_ENCODE_THREADS = 2  # chunks encoding at once in add_episode (the codecs release the GIL)
_ENCODE_BATCH = 64  # chunks encoded before they are stored, which bounds the memory held


def _one_step_chunks(array: zarr.Array) -> bool:
    """A plain zarr-2 array chunked one step per chunk (camera frames, by default)."""
    md = array.metadata
    return (
        md.zarr_format == 2
        and array.ndim >= 2
        and array.chunks[0] == 1
        and tuple(array.chunks[1:]) == tuple(array.shape[1:])
        and not md.filters
        and md.order == "C"
    )


def _write_steps(array: zarr.Array, start: int, values: np.ndarray) -> None:
    """Write ``values`` into the one-step chunks of ``array`` from step ``start`` on.

    zarr's own write spends ~1.5 ms a chunk outside the codec (its async pipeline per chunk
    and a comparison with the fill value), four times a 240x320 frame's JPEG encode. Here the
    codec runs in a few threads and the chunks are stored concurrently, as the bytes zarr's
    zarr-2 codec pipeline would write (native byte order, C order, then the compressor).
    """
    md = array.metadata
    tail = (0,) * (array.ndim - 1)
    prototype = default_buffer_prototype()
    limit = zarr.config.get("async.concurrency")

    def encode(step: int):
        chunk = np.ascontiguousarray(values[step : step + 1], dtype=array.dtype)
        data = chunk if md.compressor is None else md.compressor.encode(chunk)
        return prototype.buffer.from_bytes(ensure_bytes(data))

    with ThreadPoolExecutor(_ENCODE_THREADS) as pool:
        for first in range(0, len(values), _ENCODE_BATCH):
            steps = range(first, min(first + _ENCODE_BATCH, len(values)))
            paths = [array.store_path / md.encode_chunk_key((start + i, *tail)) for i in steps]
            items = list(zip(paths, pool.map(encode, steps), strict=True))
            sync(concurrent_map(items, lambda path, chunk: path.set(chunk), limit))


class _FrameChunkReader:
    """Decodes one-step chunks straight from an in-memory copy's chunk dict.

    A zarr read goes through its async event loop (~0.6 ms a call, more than a JPEG
    frame's decode); a data loader reads thousands of frames a second, so frame reads of
    in-memory copies skip it. Only plain zarr-2 arrays chunked one step per chunk qualify.
    """

    def __init__(self, array: zarr.Array, chunks: Mapping[str, Any]):
        md = array.metadata
        self.chunks = chunks
        self.codec = md.compressor
        self.prefix = array.path + "/"
        self.tail = (0,) * (array.ndim - 1)
        self.encode_key = md.encode_chunk_key
        self.frame_shape = tuple(array.shape[1:])
        self.dtype = array.dtype
        self.fill = md.fill_value if md.fill_value is not None else 0

    def read(self, steps: range) -> np.ndarray:
        out = np.empty((len(steps), *self.frame_shape), dtype=self.dtype)
        for j, i in enumerate(steps):
            raw = self.chunks.get(self.prefix + self.encode_key((i, *self.tail)))
            if raw is None:  # zarr skips chunks that equal the fill value
                out[j] = self.fill
                continue
            data = raw.as_numpy_array()
            if self.codec is not None:
                data = np.asarray(self.codec.decode(data))
            out[j] = data.view(self.dtype).reshape(self.frame_shape)
        return out


class CommittedArray:
    """Read view of a data array limited to its committed steps (``n_steps`` rows)."""

    def __init__(self, array: zarr.Array, n_steps: int, frames: _FrameChunkReader | None = None):
        self.array = array
        self.n_steps = int(n_steps)
        self._frames = frames

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.n_steps, *self.array.shape[1:])

    @property
    def dtype(self) -> np.dtype:
        return self.array.dtype

    @property
    def ndim(self) -> int:
        return self.array.ndim

    @property
    def chunks(self) -> tuple[int, ...]:
        return self.array.chunks

    @property
    def compressors(self):
        return self.array.compressors

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize

    @property
    def nbytes_stored(self) -> int:
        return int(self.array.nbytes_stored())

    def __len__(self) -> int:
        return self.n_steps

    def _time_index(self, index: Any) -> Any:
        if isinstance(index, slice):
            return slice(*index.indices(self.n_steps))
        if isinstance(index, (int, np.integer)):
            i = int(index)
            if i < 0:
                i += self.n_steps
            if not 0 <= i < self.n_steps:
                raise IndexError(f"step {index} out of range for {self.n_steps} steps")
            return i
        if index is Ellipsis:
            return slice(0, self.n_steps)
        raise TypeError(f"unsupported index {index!r} (use an int or a slice along time)")

    def __getitem__(self, index: Any) -> np.ndarray:
        if self._frames is not None and isinstance(index, (slice, int, np.integer)):
            t = self._time_index(index)
            if isinstance(t, int):
                return self._frames.read(range(t, t + 1))[0]
            return self._frames.read(range(t.start, t.stop, t.step))
        if isinstance(index, tuple):
            if not index:
                return self.array[: self.n_steps]
            head = self._time_index(index[0])
            return self.array[(head, *index[1:])]
        return self.array[self._time_index(index)]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        data = self[:]
        return data if dtype is None else data.astype(dtype)

    def __repr__(self) -> str:
        return f"CommittedArray(shape={self.shape}, dtype={self.dtype}, chunks={self.chunks})"


def _is_zip(path: Path) -> bool:
    return path.is_file() and zipfile.is_zipfile(path)


class _EntryReader:
    """Raw entries (key -> bytes) of a directory or zip store, for verbatim copies."""

    def __init__(self, path: Path):
        self.path = path
        self.zip = zipfile.ZipFile(path) if _is_zip(path) else None

    def keys(self) -> list[str]:
        if self.zip is not None:
            return [n for n in self.zip.namelist() if not n.endswith("/")]
        out = []
        for dirpath, _, filenames in os.walk(self.path):
            rel = Path(dirpath).relative_to(self.path).as_posix()
            out += [name if rel == "." else f"{rel}/{name}" for name in filenames]
        return out

    def read(self, key: str) -> bytes:
        return self.zip.read(key) if self.zip is not None else (self.path / key).read_bytes()

    def __enter__(self) -> _EntryReader:
        return self

    def __exit__(self, *exc) -> None:
        if self.zip is not None:
            self.zip.close()


def _arrays_using(path: Path, codec: str) -> list[str]:
    """The arrays of the store at ``path`` whose metadata names ``codec``."""
    with _EntryReader(path) as reader:
        return sorted(
            key.rsplit("/", 1)[0]
            for key in reader.keys()
            if "/" in key  # an array's own metadata, not the root's (consolidated) listing
            and key.rsplit("/", 1)[-1] in (".zarray", "zarr.json")
            and f'"{codec}"' in reader.read(key).decode("utf-8", "replace")
        )


def _open_group(store, mode: str) -> zarr.Group:
    register_codecs()
    # Consolidated metadata may list keys a partial copy dropped: always read the tree.
    return zarr.open_group(store, mode=mode, use_consolidated=False)


class ReplayBuffer:
    """Episodes of named arrays in one zarr group. Build with ``create``, ``open`` or
    ``copy_from_path``."""

    def __init__(
        self,
        root: zarr.Group,
        path: str | None = None,
        read_only: bool = False,
        source: str | None = None,
        chunk_dict: Mapping[str, Any] | None = None,
    ):
        self.root = root
        self._chunk_dict = chunk_dict  # the raw chunks of an in-memory copy
        self.path = path
        self.read_only = read_only
        # Named in error messages: the directory, or what an in-memory copy was made from.
        self.where = path or (f"in-memory copy of {source}" if source else "in-memory store")
        try:
            self._bind()
        except UNKNOWN_CODEC_ERRORS as err:
            raise self._missing_codec(unknown_codec_name(err)) from None

    def _bind(self) -> None:
        """Find the data and meta arrays (parsing their metadata, codecs included)."""
        root = self.root
        if "data" not in root or "meta" not in root or "episode_ends" not in root["meta"]:
            raise ValueError(
                f"{self.where}: not a replay buffer (expected groups 'data' and 'meta' and the "
                f"array 'meta/episode_ends'; found {sorted(root.keys())})"
            )
        self._data: zarr.Group = root["data"]
        self._meta: zarr.Group = root["meta"]
        self._ends_array: zarr.Array = self._meta["episode_ends"]
        self._arrays: dict[str, zarr.Array] = {}
        self._refresh()

    def _missing_codec(self, codec: str) -> MissingCodecError:
        users = _arrays_using(Path(self.path), codec) if self.path else []
        arrays = ", ".join(users) if users else "an array"
        return MissingCodecError(
            f"{self.where}: {arrays} is compressed with the codec {codec!r}, which numcodecs "
            f"does not know in this Python environment; {missing_codec_fix(codec)}"
        )

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(cls, path: str | os.PathLike | None = None) -> ReplayBuffer:
        """A new empty buffer: in memory (``path=None``) or a zarr directory at ``path``."""
        register_codecs()
        if path is None:
            store = MemoryStore()
            spath = None
        else:
            p = Path(path)
            if p.exists() and (not p.is_dir() or any(p.iterdir())):
                raise FileExistsError(
                    f"{p}: already exists and is not empty; open it with "
                    f"ReplayBuffer.open({str(p)!r}, mode='a') to append"
                )
            store = LocalStore(str(p))
            spath = str(p)
        root = zarr.open_group(store, mode="w-", zarr_format=2)
        root.create_group("data")
        meta = root.create_group("meta")
        meta.create_array(
            "episode_ends",
            shape=(0,),
            dtype="int64",
            chunks=(_EPISODE_ENDS_CHUNK,),
            compressors=None,
            fill_value=0,
        )
        return cls(root, path=spath)

    @classmethod
    def open(cls, path: str | os.PathLike, mode: str = "r") -> ReplayBuffer:
        """Open an existing store (zarr format 2 or 3) read-only (``"r"``) or to append
        (``"a"``)."""
        if mode not in ("r", "a"):
            raise ValueError(f"mode must be 'r' or 'a', found {mode!r}")
        p = Path(path)
        if _is_zip(p):
            # diffusion_policy caches its image datasets as <name>.zarr.zip.
            if mode != "r":
                raise ValueError(f"{p}: zip stores open read-only; copy it to append")
            store = ZipStore(str(p), mode="r")
        elif p.is_dir():
            store = LocalStore(str(p), read_only=(mode == "r"))
        else:
            raise FileNotFoundError(f"{p}: no zarr store there")
        root = _open_group(store, mode="r" if mode == "r" else "r+")
        return cls(root, path=str(p), read_only=(mode == "r"))

    @classmethod
    def create_from_path(cls, path: str | os.PathLike, mode: str = "r") -> ReplayBuffer:
        """diffusion_policy's name for opening a store on disk: :meth:`open` with ``mode``
        ``"r"`` or ``"a"``; with ``"a"`` and nothing (or an empty directory) at ``path``, a
        new store is made there (:meth:`create`), as diffusion_policy's does."""
        p = Path(path)
        if mode == "a" and (not p.exists() or (p.is_dir() and not any(p.iterdir()))):
            return cls.create(p)
        return cls.open(p, mode=mode)

    @classmethod
    def copy_from_path(
        cls, path: str | os.PathLike, keys: Iterable[str] | None = None, progress: bool = True
    ) -> ReplayBuffer:
        """In-memory copy of a directory or zip store (all keys or ``keys``).

        Chunks are copied as stored, still compressed: camera frames stay JPEG in memory.
        """
        src = Path(path)
        source = cls.open(src, mode="r")  # validates the store and the requested keys
        wanted = source.keys() if keys is None else list(keys)
        missing = [k for k in wanted if k not in source]
        if missing:
            raise KeyError(f"{src}: keys {missing} not in store; available {source.keys()}")
        prefixes = ["meta/"] + [f"data/{k}/" for k in wanted]

        def wanted_entry(key: str) -> bool:
            name = key.rsplit("/", 1)[-1]
            if name.endswith(".partial"):
                return False  # a write torn by a crash
            is_metadata = name in (".zgroup", ".zattrs", ".zarray", "zarr.json")
            top_level = key.count("/") == 0 or (key.startswith("data/") and key.count("/") == 1)
            return (is_metadata and top_level) or any(key.startswith(pf) for pf in prefixes)

        proto = zarr.core.buffer.default_buffer_prototype()
        store_dict: MutableMapping[str, Any] = {}
        with _EntryReader(src) as reader:
            keys_to_copy = [k for k in reader.keys() if wanted_entry(k)]
            for key in tqdm(keys_to_copy, desc=f"copy {src.name} to memory", disable=not progress):
                store_dict[key] = proto.buffer.from_bytes(reader.read(key))
        root = _open_group(MemoryStore(store_dict=store_dict), mode="r+")
        return cls(root, path=None, source=str(src), chunk_dict=store_dict)

    # ------------------------------------------------------------------ bookkeeping
    def _refresh(self) -> None:
        raw = np.asarray(self._ends_array[:], dtype=np.int64)
        # Keep the strictly increasing prefix: an interrupted commit leaves a fill value.
        n_valid = 0
        prev = 0
        for end in raw:
            if end <= prev:
                break
            prev = end
            n_valid += 1
        self._episode_ends = raw[:n_valid].copy()
        self._arrays = dict(sorted(self._data.arrays()))
        self._frame_readers = {}
        if self._chunk_dict is not None:
            for name, arr in self._arrays.items():
                if _one_step_chunks(arr):
                    self._frame_readers[name] = _FrameChunkReader(arr, self._chunk_dict)
        n_steps = self.n_steps
        short = {k: a.shape[0] for k, a in self._arrays.items() if a.shape[0] < n_steps}
        if short:
            raise ValueError(
                f"{self.where}: data arrays shorter than episode_ends[-1]={n_steps}: {short}"
            )

    @property
    def episode_ends(self) -> np.ndarray:
        return self._episode_ends

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(self._episode_ends, prepend=0)

    @property
    def n_episodes(self) -> int:
        return len(self._episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self._episode_ends[-1]) if len(self._episode_ends) else 0

    @property
    def attrs(self) -> MutableMapping[str, Any]:
        """Root attributes (JSON values), written through to the store on assignment."""
        return self.root.attrs

    @property
    def backend(self) -> str:
        return "memory" if self.path is None else "disk"

    def keys(self) -> list[str]:
        return list(self._arrays)

    def __contains__(self, key: object) -> bool:
        return key in self._arrays

    def __getitem__(self, key: str) -> CommittedArray:
        if key not in self._arrays:
            raise KeyError(f"{self.where}: no data key {key!r}; keys: {self.keys()}")
        return CommittedArray(self._arrays[key], self.n_steps, self._frame_readers.get(key))

    def episode_slice(self, i: int) -> slice:
        n = self.n_episodes
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"episode {i} out of range for {n} episodes")
        start = int(self._episode_ends[i - 1]) if i > 0 else 0
        return slice(start, int(self._episode_ends[i]))

    def get_episode_slice(self, i: int) -> slice:
        """diffusion_policy's name for :meth:`episode_slice`."""
        return self.episode_slice(i)

    def get_episode(self, i: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        s = self.episode_slice(i)
        return self.get_steps_slice(s.start, s.stop, keys)

    def get_steps_slice(
        self, start: int, stop: int, keys: Iterable[str] | None = None
    ) -> dict[str, np.ndarray]:
        keys = self.keys() if keys is None else list(keys)
        return {k: self[k][start:stop] for k in keys}

    def __repr__(self) -> str:
        return (
            f"ReplayBuffer({self.path or 'memory'}, episodes={self.n_episodes}, "
            f"steps={self.n_steps}, keys={self.keys()})"
        )

    # ------------------------------------------------------------------ writing
    def _validate_episode(self, data: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], int]:
        where = self.where
        if not isinstance(data, Mapping) or not data:
            raise ValueError(f"{where}: add_episode needs a non-empty dict of arrays")
        arrays = {k: np.asarray(v) for k, v in data.items()}
        for k, v in arrays.items():
            if v.ndim == 0:
                raise ValueError(f"{where}: key {k!r} is a scalar; expected (T, ...) array")
        lengths = {k: v.shape[0] for k, v in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"{where}: episode arrays differ in length: {lengths}")
        length = next(iter(lengths.values()))
        if length == 0:
            raise ValueError(f"{where}: episode has no steps")
        if self.n_episodes > 0:
            missing = sorted(set(self._arrays) - set(arrays))
            extra = sorted(set(arrays) - set(self._arrays))
            if missing or extra:
                raise ValueError(
                    f"{where}: episode keys differ from the buffer's: missing {missing}, "
                    f"unexpected {extra} (buffer keys: {sorted(self._arrays)})"
                )
            problems = []
            for k, v in arrays.items():
                arr = self._arrays[k]
                if v.dtype != arr.dtype:
                    problems.append(f"{k!r}: dtype expected {arr.dtype}, found {v.dtype}")
                if v.shape[1:] != arr.shape[1:]:
                    problems.append(
                        f"{k!r}: trailing shape expected {tuple(arr.shape[1:])}, "
                        f"found {tuple(v.shape[1:])}"
                    )
            if problems:
                detail = "; ".join(problems)
                raise ValueError(f"{where}: episode does not match the buffer: {detail}")
        return arrays, length

    def _prepare_arrays(self, arrays: dict[str, np.ndarray], chunks, compressors) -> None:
        """On an empty buffer, (re)create data arrays to fit the first episode."""
        if self.n_episodes > 0:
            return
        chunks = chunks or {}
        compressors = compressors or {}
        for name in list(self._arrays):
            # Leftovers of an interrupted first episode, or arrays of a different layout.
            old = self._arrays[name]
            new = arrays.get(name)
            if new is None or new.dtype != old.dtype or new.shape[1:] != old.shape[1:]:
                del self._data[name]
                del self._arrays[name]
        for name, value in arrays.items():
            if name not in self._arrays:
                self._prepare_new_array(name, value, chunks.get(name),
                                        compressors.get(name, _UNSET))

    def _prepare_new_array(self, name: str, value: np.ndarray, chunk, codec) -> None:
        """An empty (0, ...) data array shaped like ``value``'s steps."""
        chunk = tuple(chunk or default_chunks(value.shape, value.dtype))
        if codec is _UNSET:
            # numcodecs codecs only fit zarr-2 arrays; in a format-3 store zarr picks.
            fmt3 = self.root.metadata.zarr_format == 3
            codec = "auto" if fmt3 else [default_compressor(value.shape, value.dtype)]
        elif codec is not None and not isinstance(codec, (list, tuple)):
            codec = [codec]
        self._arrays[name] = self._data.create_array(
            name, shape=(0, *value.shape[1:]), dtype=value.dtype, chunks=chunk,
            compressors=codec
        )

    def add_episode(
        self,
        data: Mapping[str, Any],
        chunks: Mapping[str, tuple[int, ...]] | None = None,
        compressors: Mapping[str, Any] | None = None,
    ) -> None:
        """Append one episode (``{key: (T, ...) array}``); refuses bad input before writing.

        ``chunks`` / ``compressors`` override the per-key defaults when the array is created
        (first episode); a compressor of ``None`` stores the key uncompressed.
        """
        if self.read_only:
            raise PermissionError(f"{self.path}: opened read-only; open with mode='a'")
        arrays, length = self._validate_episode(data)
        self._prepare_arrays(arrays, chunks, compressors)
        start = self.n_steps
        stop = start + length
        for name, value in arrays.items():
            arr = self._arrays[name]
            # Also trims rows an interrupted append left past the commit point.
            arr.resize((stop, *arr.shape[1:]))
            if _one_step_chunks(arr):
                _write_steps(arr, start, value)
            else:
                arr[start:stop] = value
        n = self.n_episodes
        self._ends_array.resize((n + 1,))
        self._ends_array[n] = stop  # commit
        self._episode_ends = np.append(self._episode_ends, np.int64(stop))

    def add_key(self, key: str, value: np.ndarray) -> None:
        """Adds a data array to a store whose episodes lack it: ``value`` (one step's value)
        repeated over every committed step, e.g. a key later collections record that
        reads as a constant for the earlier ones."""
        if self.read_only:
            raise PermissionError(f"{self.path}: opened read-only; open with mode='a'")
        if key in self._arrays:
            raise ValueError(f"{self.where}: key {key!r} is already in the store")
        value = np.asarray(value)
        filled = np.broadcast_to(value, (self.n_steps, *value.shape))
        self._prepare_new_array(key, filled, None, _UNSET)
        self._arrays[key].resize(filled.shape)
        self._arrays[key][:] = filled

    def drop_episode(self) -> None:
        """Remove the last episode (un-commits it; its rows are overwritten by the next add)."""
        if self.read_only:
            raise PermissionError(f"{self.path}: opened read-only; open with mode='a'")
        if self.n_episodes == 0:
            raise IndexError("no episode to drop")
        n = self.n_episodes - 1
        # Zero the entry first so a later grow of the array never resurrects it.
        self._ends_array[n] = 0
        self._ends_array.resize((n,))
        self._episode_ends = self._episode_ends[:n].copy()

    # ------------------------------------------------------------------ info
    def chunk_info(self) -> dict[str, dict[str, Any]]:
        """Per key: chunks, compressors, raw bytes and stored bytes."""
        info = {}
        for name, arr in self._arrays.items():
            view = self[name]
            info[name] = {
                "shape": view.shape,
                "dtype": str(arr.dtype),
                "chunks": arr.chunks,
                "compressors": [str(c) for c in arr.compressors],
                "nbytes": view.nbytes,
                "nbytes_stored": int(arr.nbytes_stored()),
            }
        return info
