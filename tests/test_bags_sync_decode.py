"""Clock alignment and image decoding used by the bag conversion."""

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from diffpour.real_world.bags.image_decode import ImageDecodeError, decode_image
from diffpour.real_world.bags.sync import (
    SyncGapError,
    nearest_indices,
    previous_indices,
    target_clock,
)

TYPES = get_typestore(Stores.ROS2_HUMBLE).types
HEADER = TYPES["std_msgs/msg/Header"](
    stamp=TYPES["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id=""
)
NS = 1_000_000_000


def test_target_clock_spans_the_overlap_of_all_streams():
    streams = {
        "a": np.array([0, 1, 2, 3]) * NS + 50_000_000,  # starts last
        "b": np.array([0, 1, 2]) * NS + 2_000_000_000 // 10,  # ends first (2.2 s)
        "c": np.arange(0, 40) * NS // 10,
    }
    ticks = target_clock(streams, rate_hz=10.0)
    assert ticks[0] == 200_000_000  # latest first sample
    assert ticks[-1] <= 2_200_000_000
    assert ticks[-1] + NS // 10 > 2_200_000_000  # no tick left out at the end
    np.testing.assert_array_equal(np.diff(ticks), NS // 10)


def test_target_clock_refuses_empty_or_disjoint_streams():
    with pytest.raises(SyncGapError, match="no messages on b"):
        target_clock({"a": np.array([0, 1]), "b": np.array([], np.int64)}, 10.0)
    with pytest.raises(SyncGapError, match="do not overlap"):
        target_clock({"a": np.array([0, NS]), "b": np.array([2 * NS, 3 * NS])}, 10.0)


def test_nearest_indices_picks_the_closest_sample():
    stamps = np.array([0, 10, 20, 30, 45], dtype=np.int64)
    ticks = np.array([-3, 4, 6, 15, 38, 44, 60], dtype=np.int64)
    indices = nearest_indices(stamps, ticks, max_gap_s=None, stream="s")
    brute = np.abs(stamps[None, :] - ticks[:, None]).argmin(axis=1)
    np.testing.assert_array_equal(indices, brute)
    np.testing.assert_array_equal(nearest_indices(stamps[:1], ticks, None, "s"), 0)


def test_nearest_indices_reports_the_stream_and_gap():
    stamps = np.array([0, 100_000_000, 500_000_000], dtype=np.int64)
    ticks = np.array([0, 100_000_000, 300_000_000], dtype=np.int64)
    with pytest.raises(SyncGapError, match=r"/cam: .*tick 2.* 0\.200 s away"):
        nearest_indices(stamps, ticks, max_gap_s=0.1, stream="/cam")
    assert list(nearest_indices(stamps, ticks, max_gap_s=0.25, stream="/cam")) == [0, 1, 1]


def test_previous_indices_hold_the_latest_sample():
    stamps = np.array([10, 20, 30], dtype=np.int64)
    ticks = np.array([5, 10, 19, 29, 31, 100], dtype=np.int64)
    assert list(previous_indices(stamps, ticks, None, "g")) == [0, 0, 0, 1, 2, 2]


def _pattern(height=48, width=64):
    image = np.zeros((height, width, 3), np.uint8)
    image[: height // 2, :, 0] = 200  # top half red
    image[height // 2 :, :, 2] = 150  # bottom half blue
    image[:, : width // 4, 1] = 90  # left quarter green
    return image


def _raw(image, encoding, pad=0):
    height, width = image.shape[:2]
    if encoding == "bgr8":
        image = image[..., ::-1]
    rows = np.zeros((height, width * 3 + pad), np.uint8)
    rows[:, : width * 3] = image.reshape(height, -1)
    return TYPES["sensor_msgs/msg/Image"](
        header=HEADER,
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=width * 3 + pad,
        data=rows.reshape(-1),
    )


def _compressed(image, ext):
    ok, data = cv2.imencode(ext, np.ascontiguousarray(image[..., ::-1]))
    assert ok
    return TYPES["sensor_msgs/msg/CompressedImage"](
        header=HEADER, format=ext[1:], data=data.reshape(-1)
    )


@pytest.mark.parametrize("encoding,pad", [("rgb8", 0), ("bgr8", 0), ("rgb8", 8)])
def test_raw_images_decode_to_rgb(encoding, pad):
    image = _pattern()
    out = decode_image(_raw(image, encoding, pad), "sensor_msgs/msg/Image", (48, 64))
    np.testing.assert_array_equal(out, image)


@pytest.mark.parametrize("ext,tolerance", [(".png", 0), (".jpg", 12)])
def test_compressed_images_decode_to_rgb_and_resize(ext, tolerance):
    image = _pattern()
    out = decode_image(_compressed(image, ext), "sensor_msgs/msg/CompressedImage", (120, 160))
    assert out.shape == (120, 160, 3) and out.dtype == np.uint8
    # Away from the edges of the pattern the colours survive the codec and the resize.
    assert abs(int(out[20, 100, 0]) - 200) <= tolerance and out[20, 100, 2] <= tolerance
    assert abs(int(out[100, 100, 2]) - 150) <= tolerance and out[100, 100, 0] <= tolerance
    assert abs(int(out[60, 10, 1]) - 90) <= tolerance and out[60, 100, 1] <= tolerance


def test_bad_images_are_refused_with_the_reason():
    short = _raw(_pattern(), "rgb8")
    short.data = short.data[:100]
    with pytest.raises(ImageDecodeError, match="expected at least"):
        decode_image(short, "sensor_msgs/msg/Image", (48, 64))
    with pytest.raises(ImageDecodeError, match="unsupported .*'16UC1'"):
        decode_image(_raw(_pattern(), "16UC1"), "sensor_msgs/msg/Image", (48, 64))
    broken = _compressed(_pattern(), ".jpg")
    broken.data = broken.data[:50]
    with pytest.raises(ImageDecodeError, match="could not be decoded"):
        decode_image(broken, "sensor_msgs/msg/CompressedImage", (48, 64))
