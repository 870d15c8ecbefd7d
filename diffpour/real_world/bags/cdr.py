"""Read the header stamp and the fields of image messages straight from their CDR bytes.

rosbags' generic deserialiser copies a message's whole payload into a new object (~0.1 ms
for a 640x480 rgb8 frame). A camera stream needs only the stamp of every frame and the
pixels of the few frames the target clock samples, so those are read here with ``struct``
and a zero-copy numpy view. Every other message type goes through rosbags. Layouts (ROS 2
CDR: a 4-byte encapsulation header, then each field aligned to its size, counted from the
end of that header)::

    std_msgs/Header              int32 sec, uint32 nanosec, string frame_id
    sensor_msgs/Image            Header, uint32 height, uint32 width, string encoding,
                                 uint8 is_bigendian, uint32 step, uint8[] data
    sensor_msgs/CompressedImage  Header, string format, uint8[] data

The returned fields carry the names of the message's, so :mod:`image_decode` reads either.
"""

import struct
from dataclasses import dataclass

import numpy as np

_ENCAPSULATION = 4  # 0x00, then 0x00 (big endian) or 0x01 (little endian), 2 option bytes


class CdrError(ValueError):
    """A serialized message that does not have the layout of its type."""


@dataclass(frozen=True)
class RawImage:
    """The fields of a sensor_msgs/Image; ``data`` is a view into the serialized bytes."""

    height: int
    width: int
    encoding: str
    step: int
    data: np.ndarray


@dataclass(frozen=True)
class CompressedFrame:
    """The fields of a sensor_msgs/CompressedImage; ``data`` views the serialized bytes."""

    format: str
    data: np.ndarray


class _Cursor:
    """Reads the fields of one serialized message in order."""

    def __init__(self, raw: bytes, msgtype: str) -> None:
        if len(raw) < _ENCAPSULATION or raw[0] != 0 or raw[1] not in (0, 1):
            raise CdrError(f"{msgtype}: not a CDR message (encapsulation {bytes(raw[:4])!r})")
        self.raw, self.msgtype = raw, msgtype
        self.order = "<" if raw[1] else ">"
        self.pos = _ENCAPSULATION

    def _take(self, size: int, alignment: int) -> int:
        """Start of the next field of ``size`` bytes; moves past it."""
        start = self.pos + (-(self.pos - _ENCAPSULATION) % alignment)
        if start + size > len(self.raw):
            raise CdrError(
                f"{self.msgtype}: message truncated ({len(self.raw)} bytes, a field needs "
                f"{start + size})"
            )
        self.pos = start + size
        return start

    def uint32(self) -> int:
        return struct.unpack_from(self.order + "I", self.raw, self._take(4, 4))[0]

    def uint8(self) -> int:
        return self.raw[self._take(1, 1)]

    def string(self) -> str:
        length = self.uint32()  # counts the terminating NUL
        start = self._take(length, 1)
        try:
            return bytes(self.raw[start : start + max(length - 1, 0)]).decode()
        except UnicodeDecodeError as err:
            raise CdrError(f"{self.msgtype}: a string field is not UTF-8 ({err})") from None

    def bytes_view(self) -> np.ndarray:
        """A uint8[] field, without copying it."""
        count = self.uint32()
        return np.frombuffer(self.raw, np.uint8, count, self._take(count, 1))

    def header(self) -> int:
        """A std_msgs/Header; returns its stamp in ns."""
        sec, nanosec = struct.unpack_from(self.order + "iI", self.raw, self._take(8, 4))
        self.string()  # frame_id
        return sec * 1_000_000_000 + nanosec


def header_stamp(raw: bytes, msgtype: str) -> int:
    """The header stamp (ns) of a message whose first field is a std_msgs/Header."""
    return _Cursor(raw, msgtype).header()


def parse_image(raw: bytes) -> RawImage:
    """A serialized sensor_msgs/Image."""
    cursor = _Cursor(raw, "sensor_msgs/msg/Image")
    cursor.header()
    height, width, encoding = cursor.uint32(), cursor.uint32(), cursor.string()
    cursor.uint8()  # is_bigendian: the 8-bit encodings read here have no byte order
    step = cursor.uint32()
    return RawImage(height, width, encoding, step, cursor.bytes_view())


def parse_compressed_image(raw: bytes) -> CompressedFrame:
    """A serialized sensor_msgs/CompressedImage."""
    cursor = _Cursor(raw, "sensor_msgs/msg/CompressedImage")
    cursor.header()
    image_format = cursor.string()
    return CompressedFrame(image_format, cursor.bytes_view())
