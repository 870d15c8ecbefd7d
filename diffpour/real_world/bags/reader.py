"""Find rosbag2 recordings, fingerprint them and read their topics into arrays.

Reads both storage formats (sqlite3 ``.db3`` and ``.mcap``), as bag folders with a
``metadata.yaml`` or as bare storage files, with ``rosbags`` (no ROS installation).
"""

import hashlib
from collections.abc import Collection, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from diffpour.real_world.bags.cdr import CdrError, header_stamp
from diffpour.real_world.bags.conversion_spec import BagConfigError
from diffpour.real_world.bags.image_decode import IMAGE_MSGTYPES
from diffpour.real_world.bags.ros_types import LBR_STATE, LBR_STATE_JOINT_FIELDS, typestore

STORAGE_SUFFIXES = (".db3", ".mcap")
_FINGERPRINT_SPAN = 1 << 20  # bytes hashed at the head and at the tail of each storage file

JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64 = "std_msgs/msg/Float64"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"


class BagContentError(ValueError):
    """A bag's messages cannot be turned into an episode (the bag is reported and skipped)."""


def find_bags(inputs: str | Path | Iterable[str | Path]) -> list[Path]:
    """Bags named by ``inputs``: bag folders, storage files, or folders holding either."""
    if isinstance(inputs, str | Path):
        inputs = [inputs]
    bags: list[Path] = []
    for item in inputs:
        path = Path(item).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"input: {path} does not exist")
        found = [path] if _is_bag(path) else _bags_below(path)
        if not found:
            raise FileNotFoundError(
                f"input: no rosbag2 bag at or below {path} (expected a folder with "
                f"metadata.yaml or a {'/'.join(STORAGE_SUFFIXES)} file)"
            )
        bags.extend(bag for bag in found if bag not in bags)
    return bags


def _is_bag(path: Path) -> bool:
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix in STORAGE_SUFFIXES


def _bags_below(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    bags = []
    for child in sorted(folder.iterdir()):
        if _is_bag(child):
            bags.append(child)
        elif child.is_dir():
            bags.extend(_bags_below(child))
    return bags


def bag_fingerprint(bag: Path) -> str:
    """Content id of a bag that survives renaming and moving it.

    Hashes metadata.yaml and, per storage file, its size plus its first and last MiB:
    cheap for multi-GB recordings and distinct for any two real recordings.
    """
    files = [bag] if bag.is_file() else sorted(p for p in bag.iterdir() if p.is_file())
    digest = hashlib.sha256()
    for path in files:
        if path.name != "metadata.yaml" and path.suffix not in STORAGE_SUFFIXES:
            continue
        size = path.stat().st_size
        digest.update(f"{path.suffix}:{size}:".encode())
        with path.open("rb") as stream:
            digest.update(stream.read(_FINGERPRINT_SPAN))
            if size > _FINGERPRINT_SPAN:
                stream.seek(max(_FINGERPRINT_SPAN, size - _FINGERPRINT_SPAN))
                digest.update(stream.read())
    return digest.hexdigest()[:24]


@dataclass
class TopicSamples:
    """The messages of one topic, sorted by timestamp.

    ``stamps`` are int64 ns: the header stamp where the message has one (and it is set),
    else the time the bag recorded it. ``fields`` hold one row per message. ``keys`` identify
    each message for a second read: (record time ns, stamp ns).
    """

    topic: str
    msgtype: str
    stamps: np.ndarray
    keys: list[tuple[int, int]] = field(default_factory=list)
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    names: tuple[str, ...] = ()


class _TopicCollector:
    """Accumulates the fields of one topic's messages while the bag is read."""

    def __init__(self, bag: Path, topic: str, msgtype: str) -> None:
        self.bag, self.topic, self.msgtype = bag, topic, msgtype
        self.stamps: list[int] = []
        self.log_times: list[int] = []
        self.rows: dict[str, list[np.ndarray]] = {}
        self.names: tuple[str, ...] | None = None

    def add(self, log_time: int, stamp: int, fields: dict[str, np.ndarray]) -> None:
        self.stamps.append(stamp if stamp else log_time)
        self.log_times.append(log_time)
        for name, value in fields.items():
            self.rows.setdefault(name, []).append(value)

    def extract(self, msg) -> dict[str, np.ndarray]:
        """The fields of one deserialized message."""
        if self.msgtype == JOINT_STATE:
            names = tuple(msg.name)
            if self.names is None:
                self.names = names
            elif names != self.names:
                raise BagContentError(
                    f"{self.topic}: joint names changed within the bag, from "
                    f"{list(self.names)} to {list(names)}"
                )
            return {
                "position": np.asarray(msg.position, dtype=np.float64),
                "effort": np.asarray(msg.effort, dtype=np.float64),
            }
        if self.msgtype == FLOAT64:
            return {"data": np.array([msg.data], dtype=np.float64)}
        if self.msgtype == FLOAT64_MULTI_ARRAY:
            return {"data": np.asarray(msg.data, dtype=np.float64)}
        if self.msgtype == LBR_STATE:
            return {
                name: np.asarray(getattr(msg, name), dtype=np.float64)
                for name in LBR_STATE_JOINT_FIELDS
            }
        if self.msgtype == WRENCH_STAMPED:
            force, torque = msg.wrench.force, msg.wrench.torque
            return {
                "wrench": np.array(
                    [force.x, force.y, force.z, torque.x, torque.y, torque.z], dtype=np.float64
                )
            }
        raise BagConfigError(f"bag {self.bag}: topic {self.topic}: unsupported type {self.msgtype}")

    def finish(self) -> TopicSamples:
        stamps = np.asarray(self.stamps, dtype=np.int64)
        order = np.argsort(stamps, kind="stable")
        fields = {}
        for name, rows in self.rows.items():
            widths = {row.shape[0] for row in rows}
            if len(widths) != 1:
                raise BagContentError(
                    f"{self.topic}: field {name!r} changes length within the bag "
                    f"(found lengths {sorted(widths)})"
                )
            fields[name] = np.stack(rows)[order]
        return TopicSamples(
            topic=self.topic,
            msgtype=self.msgtype,
            stamps=stamps[order],
            keys=[(self.log_times[i], self.stamps[i]) for i in order],
            fields=fields,
            names=self.names or (),
        )


def _header_stamp(msg) -> int:
    header = getattr(msg, "header", None)
    if header is None:
        return 0
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


class BagFile:
    """An open bag: its topics and their messages. Use as a context manager."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        # Bags without embedded message definitions are read with the ROS 2 Humble types
        # and the lbr stack's LBRState.
        self._reader = AnyReader([self.path], default_typestore=typestore())

    def __enter__(self) -> "BagFile":
        self._reader.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self._reader.close()

    @property
    def topics(self) -> dict[str, str | None]:
        """Topic name → message type (None where connections disagree)."""
        return {name: info.msgtype for name, info in self._reader.topics.items()}

    def _connections(self, topics: Iterable[str]):
        wanted = set(topics)
        return [c for c in self._reader.connections if c.topic in wanted]

    def read_topics(self, topics: Sequence[str]) -> dict[str, TopicSamples]:
        """Read every message of ``topics`` once; images keep only their timestamps."""
        connections = self._connections(topics)
        types = self.topics
        collectors = {
            topic: _TopicCollector(self.path, topic, types[topic]) for topic in set(topics)
        }
        for connection, log_time, raw in self._reader.messages(connections=connections):
            collector = collectors[connection.topic]
            if connection.msgtype in IMAGE_MSGTYPES:
                # Pixels are decoded later, only for the frames the clock samples.
                collector.add(log_time, _image_stamp(connection, raw), {})
            else:
                msg = self._reader.deserialize(raw, connection.msgtype)
                collector.add(log_time, _header_stamp(msg), collector.extract(msg))
        return {topic: collector.finish() for topic, collector in collectors.items()}

    def iter_images(
        self, wanted: Mapping[str, Collection[tuple[int, int]]]
    ) -> Iterator[tuple[str, str, tuple[int, int], bytes]]:
        """Yield (topic, msgtype, key, serialized message) of the image messages ``wanted``
        names (topic → keys of ``read_topics``), in record order; the caller parses them."""
        connections = self._connections(wanted)
        if _sqlite_only(self.path):
            # rosbag2's sqlite3 storage indexes messages by record time, so one query per
            # wanted record time reads just those rows, not every frame of every camera.
            # (rosbags' mcap reader walks its whole chunk list per query: scan mcap once.)
            times = sorted({log_time for keys in wanted.values() for log_time, _ in keys})
            messages = chain.from_iterable(
                self._reader.messages(connections=connections, start=t, stop=t + 1) for t in times
            )
        else:
            messages = self._reader.messages(connections=connections)
        for connection, log_time, raw in messages:
            key = (log_time, _image_stamp(connection, raw) or log_time)
            if key in wanted[connection.topic]:
                yield connection.topic, connection.msgtype, key, raw


def _image_stamp(connection, raw: bytes) -> int:
    try:
        return header_stamp(raw, connection.msgtype)
    except CdrError as err:
        raise BagContentError(f"{connection.topic}: {err}") from None


def _sqlite_only(bag: Path) -> bool:
    """Whether every file of the bag is an (uncompressed) sqlite3 storage file."""
    files = [bag] if bag.is_file() else [p for p in bag.iterdir() if p.name != "metadata.yaml"]
    return bool(files) and all(p.suffix == ".db3" for p in files)
