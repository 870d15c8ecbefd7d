"""Frame encoding and validation of the policy server's wire format, over loopback TCP."""

import json
import socket

import numpy as np
import pytest

from diffpour.real_world.serving import wire


@pytest.fixture
def tcp_pair():
    """A connected (sender, receiver) pair of TCP sockets on 127.0.0.1."""
    listener = socket.create_server(("127.0.0.1", 0))
    sender = socket.create_connection(listener.getsockname(), timeout=5.0)
    receiver, _ = listener.accept()
    receiver.settimeout(5.0)
    listener.close()
    yield sender, receiver
    sender.close()
    receiver.close()


def raw_frame(header: dict | bytes, payload: bytes = b"", magic=wire.MAGIC, version=None,
              payload_len=None) -> bytes:
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    version = wire.PROTOCOL_VERSION if version is None else version
    n = len(payload) if payload_len is None else payload_len
    return wire.PREFIX.pack(magic, version, len(raw), n) + raw + payload


def test_round_trip_keeps_every_dtype_shape_and_value(tcp_pair):
    sender, receiver = tcp_pair
    rng = np.random.default_rng(0)
    arrays = {
        "frame": rng.integers(0, 256, (4, 5, 3), dtype=np.uint8),
        "state": rng.normal(size=16).astype(np.float32),
        "big_endian": np.arange(6, dtype=">f8").reshape(2, 3),
        "flags": np.array([True, False, True]),
        "empty": np.zeros((0, 7), dtype=np.int16),
        "scalar": np.float64(3.25),
        "strided": np.arange(20, dtype=np.int64).reshape(4, 5)[:, ::2],
    }
    wire.send_message(sender, "act", {"seed": 3, "note": "x"}, arrays, request_id=41)
    msg = wire.recv_message(receiver)
    assert (msg.type, msg.id, msg.fields) == ("act", 41, {"seed": 3, "note": "x"})
    assert list(msg.arrays) == list(arrays)
    for name, value in arrays.items():
        got = msg.arrays[name]
        assert got.shape == np.shape(value)
        assert got.dtype == np.asarray(value).dtype.newbyteorder("=")
        np.testing.assert_array_equal(got, value)
    assert msg.arrays["state"].flags.writeable


def test_refuses_sending_object_arrays(tcp_pair):
    sender, _ = tcp_pair
    with pytest.raises(TypeError, match="array 'names': dtype object cannot be sent"):
        wire.send_message(sender, "act", arrays={"names": np.array(["a", None], dtype=object)})


@pytest.mark.parametrize(
    ("kwargs", "code"),
    [
        ({"magic": b"HTTP"}, "bad_magic"),
        ({"version": 99}, "unsupported_version"),
        ({"payload_len": 10**9}, "frame_too_large"),
    ],
)
def test_bad_prefix_is_fatal(tcp_pair, kwargs, code):
    sender, receiver = tcp_pair
    sender.sendall(raw_frame({"type": "hello", "id": 1}, **kwargs))
    with pytest.raises(wire.WireError) as info:
        wire.recv_message(receiver, max_frame_bytes=1 << 20)
    assert info.value.code == code and info.value.fatal


def test_header_over_its_limit_is_refused_before_it_is_read(tcp_pair):
    sender, receiver = tcp_pair
    sender.sendall(raw_frame({"type": "hello", "pad": "x" * 5000}))
    with pytest.raises(wire.WireError, match="header of 50[0-9][0-9] bytes exceeds") as info:
        wire.recv_message(receiver, max_header_bytes=4096)
    assert info.value.fatal


def test_truncated_frame_is_fatal_and_names_the_byte_counts(tcp_pair):
    sender, receiver = tcp_pair
    spec = {"name": "a", "dtype": "float32", "shape": [4], "nbytes": 16}
    sender.sendall(raw_frame({"type": "act", "id": 2, "arrays": [spec]}, b"\0" * 16)[:-6])
    sender.shutdown(socket.SHUT_WR)
    with pytest.raises(wire.WireError, match="payload after 10 of 16 bytes") as info:
        wire.recv_message(receiver)
    assert info.value.code == "truncated_frame" and info.value.fatal


def test_clean_close_between_frames_is_not_an_error(tcp_pair):
    sender, receiver = tcp_pair
    wire.send_message(sender, "bye")
    sender.close()
    assert wire.recv_message(receiver).type == "bye"
    with pytest.raises(wire.ConnectionClosed):
        wire.recv_message(receiver)


@pytest.mark.parametrize(
    ("header", "payload", "match"),
    [
        (b"{not json", b"", "not UTF-8 JSON"),
        (b"[1, 2]", b"", "must be a JSON object"),
        ({"id": 5}, b"", "'type' must be a non-empty string"),
        ({"type": "act", "id": "7"}, b"", "'id' must be an integer"),
        (
            {"type": "act", "id": 5, "arrays": [{"name": "a", "dtype": "object", "shape": [1],
                                                 "nbytes": 8}]},
            b"\0" * 8,
            "unknown dtype 'object'",
        ),
        (
            {"type": "act", "id": 5, "arrays": [{"name": "a", "dtype": "float32",
                                                 "shape": [3], "nbytes": 8}]},
            b"\0" * 8,
            r"float32 \(3,\) needs 12 bytes, header says nbytes=8",
        ),
        (
            {"type": "act", "id": 5, "arrays": [{"name": "a", "dtype": "uint8",
                                                 "shape": [2, -1], "nbytes": 0}]},
            b"",
            "'shape' must be a list",
        ),
        (
            {"type": "act", "id": 5, "arrays": [{"name": "a", "dtype": "uint8", "shape": [2],
                                                 "nbytes": 2}]},
            b"\0" * 5,
            "announce 2 bytes in all, the frame carries 5",
        ),
        (
            {"type": "act", "id": 5, "arrays": [
                {"name": "a", "dtype": "uint8", "shape": [1], "nbytes": 1},
                {"name": "a", "dtype": "uint8", "shape": [1], "nbytes": 1}]},
            b"\0\0",
            "array 'a' appears twice",
        ),
    ],
)
def test_bad_content_is_refused_but_the_stream_stays_in_step(tcp_pair, header, payload, match):
    sender, receiver = tcp_pair
    sender.sendall(raw_frame(header, payload))
    wire.send_message(sender, "hello", request_id=6)
    with pytest.raises(wire.WireError, match=match) as info:
        wire.recv_message(receiver)
    assert not info.value.fatal
    if isinstance(header, dict) and header.get("id") == 5:
        assert info.value.request_id == 5
    # The next frame is read intact: the bad one was consumed whole.
    nxt = wire.recv_message(receiver)
    assert (nxt.type, nxt.id) == ("hello", 6)
