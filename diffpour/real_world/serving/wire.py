"""Message framing of the policy server: length-prefixed frames over TCP, no pickle.

A frame is::

    prefix   18 bytes, big-endian: magic b"DPSV" | version u16 | header bytes u32 | payload u64
    header   UTF-8 JSON object: {"type": str, "id": int | null, "fields": {...},
                                 "arrays": [{"name", "dtype", "shape", "nbytes"}, ...]}
    payload  the arrays' raw bytes, C order, little-endian, one after the other

Only plain numeric dtypes travel (:data:`ALLOWED_DTYPES`); nothing received is ever
unpickled or evaluated. Every received frame is checked: magic, version, header and payload
size limits, JSON structure, dtype names, and that each array's byte count equals its shape
times its item size and that the byte counts add up to the payload.

A :class:`WireError` says whether the stream is still in step (``fatal=False``: the whole
frame was read, only its content was bad, so the connection can go on) or not
(``fatal=True``: bad prefix, oversized or truncated frame; the connection must be closed).

On an authenticated connection (:mod:`.frame_auth`) each frame is followed by a 32-byte
HMAC tag over the whole frame; a frame whose tag does not verify is refused (fatal) before
its header is even parsed.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from diffpour.real_world.serving.frame_auth import TAG_BYTES, FrameAuth

MAGIC = b"DPSV"
PROTOCOL_VERSION = 1
PREFIX = struct.Struct("!4sHIQ")
DEFAULT_MAX_FRAME_BYTES = 64 * 1024 * 1024
DEFAULT_MAX_HEADER_BYTES = 1024 * 1024
MAX_ARRAYS = 256
MAX_NDIM = 8
# First receive buffer of a frame part; larger parts grow it as their bytes arrive.
RECV_CHUNK_BYTES = 64 * 1024

# Wire name -> numpy dtype (always little-endian on the wire).
ALLOWED_DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in (
        "bool",
        "uint8",
        "int8",
        "uint16",
        "int16",
        "uint32",
        "int32",
        "uint64",
        "int64",
        "float16",
        "float32",
        "float64",
    )
}


class WireError(Exception):
    """A frame that cannot be accepted; ``code`` is sent back in the error reply."""

    def __init__(self, code: str, message: str, fatal: bool, request_id: int | None = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.fatal = fatal
        self.request_id = request_id


class ConnectionClosed(ConnectionError):
    """The peer closed the connection between two frames."""


@dataclass
class Message:
    """One decoded frame: its type, request id, JSON fields and named arrays."""

    type: str
    id: int | None = None
    fields: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def _wire_array(name: str, value: Any) -> np.ndarray:
    array = np.asarray(value)
    dtype_name = array.dtype.name
    if dtype_name not in ALLOWED_DTYPES:
        raise TypeError(
            f"array '{name}': dtype {array.dtype} cannot be sent; allowed: "
            + ", ".join(ALLOWED_DTYPES)
        )
    # astype keeps 0-d arrays 0-d (ascontiguousarray would make them 1-d).
    return array.astype(ALLOWED_DTYPES[dtype_name], order="C", copy=False)


def encode_message(
    msg_type: str,
    fields: Mapping[str, Any] | None = None,
    arrays: Mapping[str, Any] | None = None,
    request_id: int | None = None,
    auth: FrameAuth | None = None,
) -> list[bytes | memoryview]:
    """The buffers of one frame (prefix + header, then each array without a copy, then the
    tag when ``auth`` is given)."""
    specs, buffers = [], []
    for name, value in (arrays or {}).items():
        array = _wire_array(str(name), value)
        specs.append(
            {
                "name": str(name),
                "dtype": array.dtype.name,
                "shape": list(array.shape),
                "nbytes": int(array.nbytes),
            }
        )
        buffers.append(memoryview(array.reshape(-1).view(np.uint8)))
    header = json.dumps(
        {"type": msg_type, "id": request_id, "fields": dict(fields or {}), "arrays": specs},
        allow_nan=False,
        separators=(",", ":"),
    ).encode("utf-8")
    payload_bytes = sum(spec["nbytes"] for spec in specs)
    prefix = PREFIX.pack(MAGIC, PROTOCOL_VERSION, len(header), payload_bytes)
    frame = [prefix + header, *buffers]
    if auth is not None:
        frame.append(auth.sign(frame))
    return frame


def send_message(
    sock: socket.socket,
    msg_type: str,
    fields: Mapping[str, Any] | None = None,
    arrays: Mapping[str, Any] | None = None,
    request_id: int | None = None,
    auth: FrameAuth | None = None,
) -> None:
    for buffer in encode_message(msg_type, fields, arrays, request_id, auth):
        if len(buffer):
            sock.sendall(buffer)


def _recv_exact(
    sock: socket.socket,
    n: int,
    what: str,
    at_frame_start: bool = False,
    deadline: float | None = None,
) -> bytearray:
    """``n`` bytes; with a ``deadline`` (``time.monotonic()``) they must all be in by then.

    The buffer grows as bytes arrive (doubling from :data:`RECV_CHUNK_BYTES`): a length
    announced by a peer costs memory only once the peer has sent that much.
    """
    buffer = bytearray(min(n, RECV_CHUNK_BYTES))
    got = 0
    while got < n:
        if got == len(buffer):
            buffer.extend(bytes(min(len(buffer), n - got)))
        if deadline is not None:
            sock.settimeout(max(deadline - time.monotonic(), 1e-6))
        try:
            with memoryview(buffer) as view, view[got:] as free:
                k = sock.recv_into(free)
        except TimeoutError:
            if at_frame_start and got == 0:
                raise
            raise WireError(
                "truncated_frame", f"timed out in the {what} after {got} of {n} bytes", fatal=True
            ) from None
        if k == 0:
            if at_frame_start and got == 0:
                raise ConnectionClosed("the peer closed the connection")
            raise WireError(
                "truncated_frame",
                f"connection closed in the {what} after {got} of {n} bytes",
                fatal=True,
            )
        got += k
    return buffer


def _check_prefix(prefix: bytes, max_frame_bytes: int, max_header_bytes: int) -> tuple[int, int]:
    magic, version, header_bytes, payload_bytes = PREFIX.unpack(prefix)
    if magic != MAGIC:
        raise WireError("bad_magic", f"frame starts with {magic!r}, expected {MAGIC!r}", fatal=True)
    if version != PROTOCOL_VERSION:
        raise WireError(
            "unsupported_version",
            f"protocol version {version}, this side speaks version {PROTOCOL_VERSION}",
            fatal=True,
        )
    if header_bytes > max_header_bytes:
        raise WireError(
            "frame_too_large",
            f"header of {header_bytes} bytes exceeds the limit of {max_header_bytes} bytes",
            fatal=True,
        )
    total = PREFIX.size + header_bytes + payload_bytes
    if total > max_frame_bytes:
        raise WireError(
            "frame_too_large",
            f"frame of {total} bytes exceeds max_frame_bytes={max_frame_bytes}",
            fatal=True,
        )
    return header_bytes, payload_bytes


def _parse_header(raw: bytes) -> dict[str, Any]:
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError("bad_header", f"header is not UTF-8 JSON ({exc})", fatal=False) from None
    except RecursionError:
        raise WireError("bad_header", "header JSON is nested too deeply", fatal=False) from None
    if not isinstance(header, dict):
        raise WireError(
            "bad_header", f"header must be a JSON object, found {type(header).__name__}", False
        )
    request_id = header.get("id")
    if request_id is not None and (isinstance(request_id, bool) or not isinstance(request_id, int)):
        raise WireError(
            "bad_header", f"header 'id' must be an integer, found {request_id!r}", False
        )
    msg_type = header.get("type")
    if not isinstance(msg_type, str) or not msg_type:
        raise WireError(
            "bad_header",
            f"header 'type' must be a non-empty string, found {msg_type!r}",
            False,
            request_id,
        )
    if not isinstance(header.get("fields", {}), dict):
        raise WireError("bad_header", "header 'fields' must be a JSON object", False, request_id)
    if not isinstance(header.get("arrays", []), list):
        raise WireError("bad_header", "header 'arrays' must be a JSON list", False, request_id)
    return header


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _array_specs(header: dict[str, Any], payload_bytes: int) -> list[tuple[str, np.dtype, tuple]]:
    """Checked (name, dtype, shape) of every array announced in the header."""
    request_id = header.get("id")

    def fail(message: str) -> WireError:
        return WireError("bad_array", message, fatal=False, request_id=request_id)

    specs = header.get("arrays", [])
    if len(specs) > MAX_ARRAYS:
        raise fail(f"{len(specs)} arrays in one frame, at most {MAX_ARRAYS}")
    checked, names, total = [], set(), 0
    for i, spec in enumerate(specs):
        if not isinstance(spec, dict):
            raise fail(f"arrays[{i}] must be a JSON object, found {type(spec).__name__}")
        name = spec.get("name")
        if not isinstance(name, str) or not name:
            raise fail(f"arrays[{i}]: 'name' must be a non-empty string, found {name!r}")
        if name in names:
            raise fail(f"array '{name}' appears twice")
        names.add(name)
        dtype_name = spec.get("dtype")
        if dtype_name not in ALLOWED_DTYPES:
            raise fail(
                f"array '{name}': unknown dtype {dtype_name!r}; allowed: "
                + ", ".join(ALLOWED_DTYPES)
            )
        dtype = ALLOWED_DTYPES[dtype_name]
        shape = spec.get("shape")
        if (
            not isinstance(shape, list)
            or len(shape) > MAX_NDIM
            or not all(_is_count(d) for d in shape)
        ):
            raise fail(
                f"array '{name}': 'shape' must be a list of at most {MAX_NDIM} non-negative "
                f"integers, found {shape!r}"
            )
        nbytes = spec.get("nbytes")
        expected = math.prod(shape) * dtype.itemsize
        if not _is_count(nbytes) or nbytes != expected:
            raise fail(
                f"array '{name}': {dtype_name} {tuple(shape)} needs {expected} bytes, "
                f"header says nbytes={nbytes!r}"
            )
        total += nbytes
        checked.append((name, dtype, tuple(shape)))
    if total != payload_bytes:
        raise fail(f"arrays announce {total} bytes in all, the frame carries {payload_bytes}")
    return checked


def recv_message(
    sock: socket.socket,
    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES,
    max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
    auth: FrameAuth | None = None,
    deadline: float | None = None,
) -> Message:
    """Read and check one frame (and its tag, when ``auth`` is given).

    Raises :class:`ConnectionClosed` when the peer closed the connection before a frame,
    ``TimeoutError`` when the socket's timeout (or ``deadline``) passed before a frame began,
    and :class:`WireError` for a bad frame (``fatal`` says whether the stream is still in
    step). ``deadline`` (``time.monotonic()``): the whole frame must be in by then, however
    its bytes trickle in (the socket's own timeout is restored afterwards); without it each
    read waits up to the socket's timeout. The arrays share one writable receive buffer (no
    copy).
    """
    timeout = sock.gettimeout()
    try:
        prefix = _recv_exact(sock, PREFIX.size, "frame prefix", True, deadline)
        header_bytes, payload_bytes = _check_prefix(
            bytes(prefix), max_frame_bytes, max_header_bytes
        )
        raw_header = _recv_exact(sock, header_bytes, "frame header", deadline=deadline)
        payload = _recv_exact(sock, payload_bytes, "frame payload", deadline=deadline)
        tag = None if auth is None else _recv_exact(sock, TAG_BYTES, "frame tag", deadline=deadline)
    finally:
        if deadline is not None:
            sock.settimeout(timeout)
    if auth is not None and not auth.verify((prefix, raw_header, payload), bytes(tag)):
        raise WireError(
            "bad_tag",
            "the frame's HMAC tag does not verify: wrong secret, or the frame was altered, "
            "replayed or reordered",
            fatal=True,
        )
    # The whole frame is in: from here on a bad frame leaves the stream in step.
    header = _parse_header(bytes(raw_header))
    specs = _array_specs(header, payload_bytes)
    arrays, offset = {}, 0
    for name, dtype, shape in specs:
        count = math.prod(shape)
        arrays[name] = np.frombuffer(payload, dtype=dtype, count=count, offset=offset).reshape(
            shape
        )
        offset += count * dtype.itemsize
    return Message(
        type=header["type"], id=header.get("id"), fields=header.get("fields", {}), arrays=arrays
    )
