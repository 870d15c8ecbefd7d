"""Decode ROS 2 image messages into resized RGB uint8 frames with OpenCV."""

import cv2
import numpy as np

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


class ImageDecodeError(ValueError):
    """An image message that cannot be turned into an RGB frame."""


def _raw_to_rgb(msg) -> np.ndarray:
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
    image = rows.reshape(height, width, channels)
    return image if conversion is None else cv2.cvtColor(image, conversion)


def _compressed_to_rgb(msg) -> np.ndarray:
    buffer = np.asarray(msg.data, dtype=np.uint8)
    decoded = cv2.imdecode(buffer, cv2.IMREAD_COLOR) if buffer.size else None
    if decoded is None:
        raise ImageDecodeError(
            f"sensor_msgs/CompressedImage (format {msg.format!r}, {buffer.size} bytes) "
            "could not be decoded; expected jpeg or png data"
        )
    # OpenCV decodes colour images in BGR order (image_transport also compresses bgr8).
    return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)


def decode_image(msg, msgtype: str, size: tuple[int, int]) -> np.ndarray:
    """Return the frame of ``msg`` as RGB uint8 of shape ``(height, width, 3)`` = ``size``."""
    if msgtype == IMAGE_MSGTYPE:
        image = _raw_to_rgb(msg)
    elif msgtype == COMPRESSED_IMAGE_MSGTYPE:
        image = _compressed_to_rgb(msg)
    else:
        raise ImageDecodeError(f"expected one of {IMAGE_MSGTYPES}, found message type {msgtype!r}")
    height, width = size
    if image.shape[:2] != (height, width):
        # INTER_AREA averages source pixels when shrinking, which avoids aliasing.
        shrinking = image.shape[0] > height or image.shape[1] > width
        interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
        image = cv2.resize(image, (width, height), interpolation=interpolation)
    return np.ascontiguousarray(image, dtype=np.uint8)
