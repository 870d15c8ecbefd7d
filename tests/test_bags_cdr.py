"""The fast paths of the bag conversion against the plain ones they replace: image messages
parsed straight from CDR against rosbags' deserialiser, frames read and decoded only where
the clock samples them against decoding every message, JPEG decoded at a reduced scale
against a full decode, and a bad image message against its one-line report."""

import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pytest
from omegaconf import OmegaConf
from rosbags.highlevel import AnyReader

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.real_world.bags import cdr
from diffpour.real_world.bags.conversion_spec import ConversionSpec
from diffpour.real_world.bags.convert import convert_bags
from diffpour.real_world.bags.episode import read_episode
from diffpour.real_world.bags.image_decode import (
    IMAGE_MSGTYPES,
    decode_image,
    jpeg_size,
    parse_image_message,
)
from diffpour.real_world.bags.ros_types import typestore
from diffpour.real_world.bags.synthetic import DEFAULT_CAMERA_TOPICS, write_synthetic_bag

CONFIG = Path(__file__).resolve().parents[1] / "conf" / "convert_bags.yaml"
TYPES = typestore().types
SIZE = (240, 320)  # the stored frame size of the shipped config


def stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def photo(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A smooth RGB image with detail at several scales (what a camera sees, not noise)."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (height // 16 + 1, width // 16 + 1, 3), dtype=np.uint8)
    image = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    yy, xx = np.mgrid[0:height, 0:width]
    stripes = (40 * np.sin(xx / 3.0 + yy / 7.0))[..., None]
    return np.clip(image + stripes, 0, 255).astype(np.uint8)


def image_msg(rgb: np.ndarray, encoding: str, frame_id: str, pad: int = 0):
    height, width = rgb.shape[:2]
    pixels = {
        "rgb8": rgb,
        "bgr8": rgb[..., ::-1],
        "rgba8": np.dstack([rgb, np.full((height, width), 7, np.uint8)]),
        "bgra8": np.dstack([rgb[..., ::-1], np.full((height, width), 7, np.uint8)]),
        "mono8": rgb[..., :1],
    }[encoding]
    step = width * pixels.shape[2] + pad
    rows = np.zeros((height, step), np.uint8)
    rows[:, : step - pad] = pixels.reshape(height, -1)
    return TYPES["sensor_msgs/msg/Image"](
        header=header(frame_id),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=step,
        data=rows.reshape(-1),
    )


def header(frame_id: str, sec: int = 1_700_000_123, nanosec: int = 456_789_012):
    time = TYPES["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    return TYPES["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)


def jpeg_msg(rgb: np.ndarray, frame_id: str = "camera_0", quality: int = 90):
    ok, data = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return TYPES["sensor_msgs/msg/CompressedImage"](
        header=header(frame_id), format="rgb8; jpeg compressed bgr8", data=data.reshape(-1)
    )


def assert_same_fields(parsed, msg) -> None:
    """What the direct parser read equals what rosbags deserialised, field by field."""
    if isinstance(parsed, cdr.RawImage):
        fields = ("height", "width", "encoding", "step")
    else:
        fields = ("format",)
    for name in fields:
        assert getattr(parsed, name) == getattr(msg, name), name
    np.testing.assert_array_equal(parsed.data, np.asarray(msg.data))


# ------------------------------------------------------------------ the CDR parser


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("frame_id", ["", "a", "cam", "camera_top_optical_frame"])
def test_image_fields_and_stamps_equal_rosbags_for_any_alignment(little_endian, frame_id):
    # Strings of different lengths shift every later field's alignment.
    rgb = photo(6, 10)
    messages = [
        image_msg(rgb, "rgb8", frame_id),
        image_msg(rgb, "bgr8", frame_id, pad=3),
        image_msg(rgb, "mono8", frame_id, pad=1),
        jpeg_msg(rgb, frame_id),
    ]
    store = typestore()
    for msg in messages:
        msgtype = msg.__msgtype__
        raw = bytes(store.serialize_cdr(msg, msgtype, little_endian=little_endian))
        assert_same_fields(parse_image_message(raw, msgtype), store.deserialize_cdr(raw, msgtype))
        assert cdr.header_stamp(raw, msgtype) == stamp_ns(msg)


def test_a_truncated_or_foreign_message_is_refused_with_the_reason():
    raw = bytes(typestore().serialize_cdr(image_msg(photo(4, 4), "rgb8", "cam"), IMAGE_MSGTYPES[0]))
    with pytest.raises(cdr.CdrError, match="truncated"):
        cdr.parse_image(raw[:-1])
    with pytest.raises(cdr.CdrError, match="truncated"):
        cdr.header_stamp(raw[:10], IMAGE_MSGTYPES[0])
    with pytest.raises(cdr.CdrError, match="not a CDR message"):
        cdr.parse_image(b"\x00\x09" + raw[2:])


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """One short recording per storage format, every camera in another format."""
    root = tmp_path_factory.mktemp("cdr_bags")
    formats = ["rgb8", "bgr8", "jpeg"]
    return {
        storage: write_synthetic_bag(
            root / storage, storage=storage, duration_s=1.5, image_formats=formats, seed=30
        ).path
        for storage in ("sqlite3", "mcap")
    }


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_every_image_message_of_a_bag_parses_as_rosbags_reads_it(bags, storage):
    with AnyReader([bags[storage]], default_typestore=typestore()) as reader:
        cameras = [c for c in reader.connections if c.msgtype in IMAGE_MSGTYPES]
        assert len(cameras) == 3
        count = 0
        for connection, _, raw in reader.messages(connections=cameras):
            msg = reader.deserialize(raw, connection.msgtype)
            assert cdr.header_stamp(raw, connection.msgtype) == stamp_ns(msg)
            assert_same_fields(parse_image_message(raw, connection.msgtype), msg)
            count += 1
    assert count >= 3 * 45  # 1.5 s at 30 Hz per camera


# ------------------------------------------------------------------ frame selection


def spec() -> ConversionSpec:
    return ConversionSpec.from_config(OmegaConf.load(CONFIG))


def frames_decoding_every_message(bag: Path, ticks: np.ndarray) -> dict[str, np.ndarray]:
    """The camera fields as a converter that deserialises and decodes every frame with
    rosbags, then keeps the one nearest to each tick, makes them."""
    frames = {}
    with AnyReader([bag], default_typestore=typestore()) as reader:
        for key, topic in DEFAULT_CAMERA_TOPICS.items():
            connections = [c for c in reader.connections if c.topic == topic]
            decoded, stamps = [], []
            for connection, _, raw in reader.messages(connections=connections):
                msg = reader.deserialize(raw, connection.msgtype)
                decoded.append(decode_image(msg, connection.msgtype, SIZE))
                stamps.append(stamp_ns(msg))
            nearest = np.abs(np.array(stamps)[None, :] - ticks[:, None]).argmin(axis=1)
            frames[key] = np.stack([decoded[i] for i in nearest])
    return frames


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_frames_read_and_decoded_only_at_the_ticks_equal_decoding_them_all(bags, storage):
    # sqlite3 bags are read by one query per selected frame, mcap bags in one scan.
    episode = read_episode(bags[storage], spec())
    ticks = np.round(episode.data["timestamp"] * 1e9).astype(np.int64)
    expected = frames_decoding_every_message(bags[storage], ticks)
    for key, frames in expected.items():
        np.testing.assert_array_equal(episode.data[key], frames, err_msg=key)


def spoil_camera(bag: Path, topic: str, spoil, first_only: bool = False) -> None:
    """Rewrite the serialized messages of ``topic`` in an sqlite3 bag with ``spoil``."""
    with sqlite3.connect(next(bag.glob("*.db3"))) as db:
        rows = db.execute(
            "SELECT messages.id, data FROM messages JOIN topics ON topic_id = topics.id "
            "WHERE name = ? ORDER BY messages.id",
            (topic,),
        ).fetchall()
        for row_id, data in rows[:1] if first_only else rows:
            db.execute("UPDATE messages SET data = ? WHERE id = ?", (spoil(data), row_id))


def test_bad_image_messages_skip_the_bag_with_one_line_and_keep_the_dataset(bags, tmp_path):
    out = tmp_path / "ds.zarr"
    convert_bags(bags["mcap"], out, spec(), progress=False)
    before = ReplayBuffer.open(out).get_episode(0)
    topic = DEFAULT_CAMERA_TOPICS["camera_1"]
    inbox = tmp_path / "inbox"
    spoils = {
        # cut inside the header: found while the stamps are read
        "a_cut_header": (lambda data: data[:10], True),
        # cut after the header: found when the sampled frames are parsed
        "b_cut_pixels": (lambda data: data[:30], False),
        # an encoding the converter does not know (same length, so the layout holds)
        "c_encoding": (lambda data: data.replace(b"rgb8", b"yuv8"), False),
    }
    for seed, (name, (spoil, first_only)) in enumerate(spoils.items(), 31):
        bag = write_synthetic_bag(inbox / name, storage="sqlite3", duration_s=1.5, seed=seed)
        spoil_camera(bag.path, topic, spoil, first_only)
    summary = convert_bags(inbox, out, spec(), progress=False)
    reasons = {Path(name).name: reason for name, reason in summary.skipped}
    assert sorted(reasons) == sorted(spoils) and not summary.converted
    for reason in reasons.values():
        assert topic in reason and "\n" not in reason
    assert "truncated" in reasons["a_cut_header"] and "truncated" in reasons["b_cut_pixels"]
    assert "unsupported sensor_msgs/Image encoding 'yuv8'" in reasons["c_encoding"]
    buffer = ReplayBuffer.open(out)
    assert buffer.n_episodes == 1
    for key, values in buffer.get_episode(0).items():
        np.testing.assert_array_equal(values, before[key])


# ------------------------------------------------------------------ decoding


@pytest.mark.parametrize("source", [(480, 640), (960, 1280), (500, 660)])
def test_jpeg_decoded_at_a_reduced_scale_stays_within_jpeg_error(source):
    rgb = photo(*source)
    msg = jpeg_msg(rgb)
    assert jpeg_size(np.asarray(msg.data)) == source
    fast = decode_image(msg, IMAGE_MSGTYPES[1], SIZE)
    full = cv2.imdecode(np.asarray(msg.data), cv2.IMREAD_COLOR)[..., ::-1]
    plain = cv2.resize(full, SIZE[::-1], interpolation=cv2.INTER_AREA)
    exact = cv2.resize(rgb, SIZE[::-1], interpolation=cv2.INTER_AREA)
    assert fast.shape == (*SIZE, 3)
    fast_error = np.abs(fast.astype(int) - exact).mean()
    plain_error = np.abs(plain.astype(int) - exact).mean()
    assert fast_error < max(1.5 * plain_error, 1.0), (fast_error, plain_error)
    assert np.abs(fast.astype(int) - plain).mean() < 1.5


def test_small_jpeg_and_png_are_decoded_in_full():
    rgb = photo(120, 160)
    fast = decode_image(jpeg_msg(rgb, quality=100), IMAGE_MSGTYPES[1], SIZE)
    assert fast.shape == (*SIZE, 3)
    enlarged = cv2.resize(rgb, SIZE[::-1], interpolation=cv2.INTER_LINEAR)
    assert np.abs(fast.astype(int) - enlarged).mean() < 2.0
    ok, png = cv2.imencode(".png", rgb)
    assert ok and jpeg_size(png.reshape(-1)) is None


@pytest.mark.parametrize("encoding", ["bgr8", "rgba8", "bgra8"])
def test_colour_conversion_after_the_resize_changes_no_pixel(encoding):
    # The frame is resized before its colours are converted, on fewer pixels.
    rgb = photo(480, 640)
    expected = decode_image(image_msg(rgb, "rgb8", "cam"), IMAGE_MSGTYPES[0], SIZE)
    got = decode_image(image_msg(rgb, encoding, "cam", pad=2), IMAGE_MSGTYPES[0], SIZE)
    np.testing.assert_array_equal(got, expected)
    gray = decode_image(image_msg(rgb, "mono8", "cam"), IMAGE_MSGTYPES[0], SIZE)
    shrunk = cv2.resize(rgb[..., 0], SIZE[::-1], interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(gray, np.repeat(shrunk[..., None], 3, axis=2))
