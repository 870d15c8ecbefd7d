"""Decode ROS 2 image messages into resized RGB uint8 frames with OpenCV."""

import struct

import cv2
import numpy as np

from diffpour.real_world.bags import cdr

IMAGE_MSGTYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_MSGTYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_MSGTYPES = (IMAGE_MSGTYPE, COMPRESSED_IMAGE_MSGTYPE)

# Raw encodings: number of channels and the OpenCV conversion to RGB (None: already RGB).
_RAW_ENCODINGS = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
}

# libjpeg can scale by 1/2, 1/4 or 1/8 while it decodes (an IDCT of fewer coefficients),
# which skips most of a full-size decode and the resize; the frame stays within the JPEG's
# own error of a full decode shrunk by area averaging.
_REDUCED_JPEG_READS = (
    (8, cv2.IMREAD_REDUCED_COLOR_8),
    (4, cv2.IMREAD_REDUCED_COLOR_4),
    (2, cv2.IMREAD_REDUCED_COLOR_2),
)
# JPEG start-of-frame markers, which carry the image size (C4, C8 and CC are other segments).
_JPEG_FRAME_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


class ImageDecodeError(ValueError):
    """An image message that cannot be turned into an RGB frame."""


def parse_image_message(raw: bytes, msgtype: str):
    """The fields of a serialized image message that :func:`decode_image` reads."""
    if msgtype == IMAGE_MSGTYPE:
        return cdr.parse_image(raw)
    if msgtype == COMPRESSED_IMAGE_MSGTYPE:
        return cdr.parse_compressed_image(raw)
    raise ImageDecodeError(f"expected one of {IMAGE_MSGTYPES}, found message type {msgtype!r}")


def _raw_pixels(msg) -> tuple[np.ndarray, int | None]:
    """The pixels of a sensor_msgs/Image and the OpenCV conversion that makes them RGB."""
    encoding = msg.encoding.lower()
    if encoding not in _RAW_ENCODINGS:
        raise ImageDecodeError(
            f"unsupported sensor_msgs/Image encoding {msg.encoding!r}; "
            f"expected one of {sorted(_RAW_ENCODINGS)}"
        )
    channels, conversion = _RAW_ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < width * channels or data.size < step * height:
        raise ImageDecodeError(
            f"sensor_msgs/Image {width}x{height} {encoding}: expected at least "
            f"{width * channels * height} bytes (step {step}), found {data.size}"
        )
    # Rows may be padded beyond width * channels: cut the padding off each row.
    rows = data[: step * height].reshape(height, step)[:, : width * channels]
    return rows.reshape(height, width, channels), conversion


def jpeg_size(data: np.ndarray) -> tuple[int, int] | None:
    """(height, width) from the frame header of JPEG bytes; None for other data."""
    view = memoryview(data)
    if bytes(view[:2]) != b"\xff\xd8":
        return None
    pos = 2
    while pos + 9 <= len(view):
        if view[pos] != 0xFF:
            return None
        marker = view[pos + 1]
        if marker == 0xFF:  # a fill byte before a marker
            pos += 1
        elif marker in _JPEG_FRAME_MARKERS:
            height, width = struct.unpack_from(">HH", view, pos + 5)
            return height, width
        else:  # a segment before the frame header: skip its length
            pos += 2 + struct.unpack_from(">H", view, pos + 2)[0]
    return None


def _read_flag(buffer: np.ndarray, size: tuple[int, int]) -> int:
    """Decode JPEG at the smallest scale that still holds ``size``; anything else in full."""
    found = jpeg_size(buffer)
    if found is not None:
        for factor, flag in _REDUCED_JPEG_READS:
            if found[0] >= factor * size[0] and found[1] >= factor * size[1]:
                return flag
    return cv2.IMREAD_COLOR


def _compressed_pixels(msg, size: tuple[int, int]) -> np.ndarray:
    """The decoded BGR pixels of a sensor_msgs/CompressedImage, at least ``size`` large."""
    buffer = np.asarray(msg.data, dtype=np.uint8)
    decoded = cv2.imdecode(buffer, _read_flag(buffer, size)) if buffer.size else None
    if decoded is None:
        raise ImageDecodeError(
            f"sensor_msgs/CompressedImage (format {msg.format!r}, {buffer.size} bytes) "
            "could not be decoded; expected jpeg or png data"
        )
    return decoded


def decode_image(msg, msgtype: str, size: tuple[int, int]) -> np.ndarray:
    """Return the frame of ``msg`` as RGB uint8 of shape ``(height, width, 3)`` = ``size``.

    ``msg`` is a deserialized message or what :func:`parse_image_message` returns.
    """
    if msgtype == IMAGE_MSGTYPE:
        image, conversion = _raw_pixels(msg)
    elif msgtype == COMPRESSED_IMAGE_MSGTYPE:
        # OpenCV decodes colour images in BGR order (image_transport also compresses bgr8).
        image, conversion = _compressed_pixels(msg, size), cv2.COLOR_BGR2RGB
    else:
        raise ImageDecodeError(f"expected one of {IMAGE_MSGTYPES}, found message type {msgtype!r}")
    height, width = size
    if image.shape[:2] != (height, width):
        # INTER_AREA averages source pixels when shrinking, which avoids aliasing.
        shrinking = image.shape[0] > height or image.shape[1] > width
        interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
        image = cv2.resize(image, (width, height), interpolation=interpolation)
    if conversion is not None:
        # After the resize, on fewer pixels: both act on each channel alone, so the order
        # does not change the frame.
        image = cv2.cvtColor(image, conversion)
    return np.ascontiguousarray(image, dtype=np.uint8)
