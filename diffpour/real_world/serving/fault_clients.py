"""Misbehaving clients of the policy server, for its fault and load tests and benchmark.

Each kind of :data:`BAD_KINDS` opens one connection, sends what such a peer would send,
half-closes, and reads until the server closes the connection or goes quiet;
:func:`bad_client` returns the frames it got back. :func:`fuzz_server` sends mutated and
random frames (:data:`FUZZ_KINDS`, :func:`fuzz_frame`) and checks each is met with an error
or the end of its connection; :func:`slow_sender` trickles bytes.
"""

from __future__ import annotations

import json
import select
import socket
import struct
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from diffpour.real_world.serving import frame_auth, wire

BAD_KINDS = (
    "random_bytes",    # noise: not even the magic
    "http_request",    # someone's browser or scanner
    "huge_prefix",     # a length prefix announcing a terabyte
    "bad_json",        # an intact frame whose header is not JSON
    "truncated",       # half a frame, then the connection closes
    "connect_close",   # a port scan
    "wrong_secret",    # the handshake, then frames tagged with another secret
)


def _frame(header: bytes | dict, payload: bytes = b"", payload_len: int | None = None) -> bytes:
    """A frame of raw ``header`` bytes (or a dict, as JSON) whose prefix announces
    ``payload_len`` payload bytes (by default, those of ``payload``)."""
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    n = len(payload) if payload_len is None else payload_len
    return wire.PREFIX.pack(wire.MAGIC, wire.PROTOCOL_VERSION, len(raw), n) + raw + payload


def _junk(kind: str, rng: np.random.Generator, sock: socket.socket) -> bytes:
    if kind == "random_bytes":
        data = rng.integers(0, 256, int(rng.integers(1, 4096)), dtype=np.uint8).tobytes()
        return b"X" + data  # never the magic by chance
    if kind == "http_request":
        return b"GET / HTTP/1.1\r\nHost: workstation\r\n\r\n"
    if kind == "huge_prefix":
        return _frame(b"{}", payload_len=1 << 40)
    if kind == "bad_json":
        return _frame(b'{"type": "act", "id": ' + rng.bytes(16).hex().encode())
    if kind == "truncated":
        header = json.dumps({"type": "act", "id": 1, "arrays": [
            {"name": "robot_state", "dtype": "float32", "shape": [16], "nbytes": 64}]}).encode()
        return _frame(header, bytes(64))[:-20]
    if kind == "wrong_secret":
        nonce = frame_auth.new_nonce()
        wire.send_message(sock, "auth", {"client_nonce": nonce.hex()}, request_id=1)
        reply = wire.recv_message(sock)
        if reply.type != "auth":  # a server without a secret says so
            return b""
        server_nonce = bytes.fromhex(reply.fields["server_nonce"])
        auth = frame_auth.FrameAuth(rng.bytes(32), nonce, server_nonce, side="client")
        return frame_bytes("hello", auth=auth)
    raise ValueError(f"unknown bad client kind {kind!r}; known: {BAD_KINDS}")


def bad_client(
    address: tuple[str, int], kind: str, rng: np.random.Generator, quiet_s: float = 0.5
) -> list[wire.Message]:
    """One connection of ``kind``; the frames the server sent back before it closed the
    connection or stayed quiet for ``quiet_s`` seconds."""
    replies = []
    with socket.create_connection(address, timeout=10.0) as sock:
        if kind == "connect_close":
            return replies
        try:
            sock.sendall(_junk(kind, rng, sock))
            sock.shutdown(socket.SHUT_WR)  # all sent: the server reads to the end, then closes
            sock.settimeout(quiet_s)
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                replies.append(wire.recv_message(sock))
        except (wire.ConnectionClosed, wire.WireError, TimeoutError, ConnectionError):
            pass  # closed, quiet, or a tag after a frame (unreadable without the secret)
    return replies


# ---------------------------------------------------------------------- frame fuzzer
FUZZ_KINDS = (
    "random_bytes",     # noise of random length
    "bad_magic",        # a frame whose magic or protocol version is wrong
    "bad_length",       # a frame whose header or payload length field lies
    "truncated",        # part of a frame, then a half-close (a client gone mid-frame)
    "reset_mid_frame",  # part of a frame, then a connection reset
    "bit_flip",         # one byte of a frame's prefix or header flipped
    "huge_shape",       # arrays announcing huge, too many or negative dimensions
    "wrong_dtype",      # observations in a dtype the policy does not take, or no dtype at all
    "wrong_shape",      # observations of the wrong shape, step count or keys
    "invalid_json",     # a whole frame whose header is not the JSON object it must be
    "nan_observation",  # NaN or Inf in an observation or its timestamp
    "bad_fields",       # request fields out of range or of the wrong type, unknown types
)


@dataclass(frozen=True)
class FuzzFrame:
    """One mutated frame. ``in_step``: it is whole, so the server answers it with one reply
    and the connection goes on; otherwise the sender ends its side after it (``reset``: with
    a connection reset). ``codes``: the error codes it may get (None: any error)."""

    kind: str
    data: bytes
    in_step: bool
    codes: frozenset[str] | None
    request_id: int | None = None
    reset: bool = False


def frame_bytes(msg_type: str, fields=None, arrays=None, request_id=None, auth=None) -> bytes:
    """One frame of :func:`.wire.encode_message` as bytes."""
    return b"".join(bytes(b) for b in wire.encode_message(msg_type, fields, arrays, request_id,
                                                          auth))


def _poisoned(
    obs: dict[str, np.ndarray], rng: np.random.Generator, timestamp: bool = True
) -> dict[str, np.ndarray]:
    """``obs`` with a NaN or Inf in one float observation (or in its ``timestamp``)."""
    floats = [k for k, v in obs.items()
              if np.asarray(v).dtype.kind == "f" and (timestamp or k != "timestamp")]
    key = floats[int(rng.integers(len(floats)))]
    values = np.array(obs[key], dtype=np.float64 if key == "timestamp" else np.float32)
    flat = values.reshape(-1)
    flat[int(rng.integers(flat.size))] = (np.nan, np.inf, -np.inf)[int(rng.integers(3))]
    return dict(obs, **{key: values})


def fuzz_frame(kind: str, rng: np.random.Generator, obs: dict[str, np.ndarray]) -> FuzzFrame:
    """A mutated frame of ``kind`` built from ``obs``, a valid observation of the served
    policy (numpy arrays as the robot side sends them). None of them is a valid ``act``
    request: the server must refuse every one without running the policy."""
    rid = int(rng.integers(1, 2**31))
    # Still refused with one byte of its header changed (a renamed timestamp would be ignored).
    poisoned = frame_bytes("act", arrays=_poisoned(obs, rng, timestamp=False), request_id=rid)
    prefix = wire.PREFIX.size
    if kind == "random_bytes":
        data = rng.integers(0, 256, int(rng.integers(1, 2048)), dtype=np.uint8).tobytes()
        return FuzzFrame(kind, b"X" + data, False, frozenset({"bad_magic", "truncated_frame"}))
    if kind == "bad_magic":
        magic, version, header_len, payload_len = wire.PREFIX.unpack(poisoned[:prefix])
        if rng.random() < 0.5:
            magic = b"X" + rng.bytes(3)
        else:
            version = int(rng.choice([0, 2, 255, 65535]))
        data = wire.PREFIX.pack(magic, version, header_len, payload_len) + poisoned[prefix:]
        return FuzzFrame(kind, data, False, frozenset({"bad_magic", "unsupported_version"}))
    if kind == "bad_length":
        magic, version, header_len, payload_len = wire.PREFIX.unpack(poisoned[:prefix])
        lie = int(rng.choice([-1, 1])) * int(rng.integers(1, 64))
        variant = int(rng.integers(5))
        if variant == 0:
            header_len = max(0, header_len + lie)
        elif variant == 1:
            payload_len = max(0, payload_len + lie)
        elif variant == 2:
            header_len = int(rng.integers(0, 2**32))
        elif variant == 3:
            payload_len = int(rng.integers(0, 2**63))
        else:  # a payload within the default frame limit that never comes
            payload_len = int(rng.integers(1 << 20, wire.DEFAULT_MAX_FRAME_BYTES // 2))
        data = wire.PREFIX.pack(magic, version, header_len, payload_len) + poisoned[prefix:]
        return FuzzFrame(kind, data, False, None)
    if kind in ("truncated", "reset_mid_frame"):
        frame = frame_bytes("act", arrays=obs, request_id=rid)
        data = frame[: int(rng.integers(1, len(frame)))]
        codes = frozenset({"truncated_frame"})
        return FuzzFrame(kind, data, False, codes, reset=kind == "reset_mid_frame")
    if kind == "bit_flip":
        data = bytearray(poisoned)
        header_end = prefix + wire.PREFIX.unpack(poisoned[:prefix])[2]
        data[int(rng.integers(header_end))] ^= 1 << int(rng.integers(8))
        return FuzzFrame(kind, bytes(data), False, None)
    if kind == "huge_shape":
        variant = int(rng.integers(4))
        # 2 or 3 dimensions of 2**14 to 2**20: beyond max_frame_bytes, within the u64 prefix
        dims = [int(d) for d in rng.integers(2**14, 2**20, int(rng.integers(2, 4)))]
        nbytes = int(np.prod(dims, dtype=object)) * 4
        spec = {"name": "robot_state", "dtype": "float32", "shape": dims, "nbytes": nbytes}
        header = {"type": "act", "id": rid, "fields": {}, "arrays": [spec]}
        if variant == 0:  # the whole payload announced: refused from the prefix
            data = _frame(header, payload_len=nbytes)
            return FuzzFrame(kind, data, False, frozenset({"frame_too_large"}))
        if variant == 1:  # announced in the header only
            return FuzzFrame(kind, _frame(header), True, frozenset({"bad_array"}), rid)
        if variant == 2:
            spec["shape"] = [1] * int(rng.integers(wire.MAX_NDIM + 1, 64))
            spec["nbytes"] = 4
        else:
            spec["shape"] = [int(rng.integers(-2**40, 0)), 16]
        return FuzzFrame(kind, _frame(header, bytes(spec["nbytes"] if variant == 2 else 0)),
                         True, frozenset({"bad_array"}), rid)
    if kind == "wrong_dtype":
        images = [k for k, v in obs.items() if np.asarray(v).dtype == np.uint8]
        floats = [k for k, v in obs.items() if np.asarray(v).dtype.kind == "f" and k != "timestamp"]
        if rng.random() < 0.5:  # a dtype that travels, but not the one the key takes
            changed = dict(obs)
            if images and rng.random() < 0.5:
                key = images[int(rng.integers(len(images)))]
                dtype = ("float32", "int16", "float64", "bool")[int(rng.integers(4))]
            else:
                key, dtype = floats[int(rng.integers(len(floats)))], "bool"
            changed[key] = np.asarray(obs[key]).astype(dtype)
            data = frame_bytes("act", arrays=changed, request_id=rid)
            return FuzzFrame(kind, data, True, frozenset({"bad_observation"}), rid)
        name = ("complex64", "object", "<f4", "float128", "U8", "", None, 7)[int(rng.integers(8))]
        header = {"type": "act", "id": rid, "fields": {}, "arrays": [
            {"name": floats[0], "dtype": name, "shape": [16], "nbytes": 64}]}
        return FuzzFrame(kind, _frame(header, bytes(64)), True, frozenset({"bad_array"}), rid)
    if kind == "wrong_shape":
        changed = dict(obs)
        key = list(k for k in obs if k != "timestamp")[int(rng.integers(len(obs) - 1))]
        value = np.asarray(obs[key])
        variant = int(rng.integers(6))
        if variant == 0:
            changed[key] = np.concatenate([value.reshape(-1), value.reshape(-1)[:1]])
        elif variant == 1:
            changed[key] = value[None].repeat(2, 0)[None]  # (1, 2, ...): one axis too many
        elif variant == 2:
            changed[key] = value[None][:0]  # an empty history
        elif variant == 3:
            changed[key] = value[None].repeat(2, 0)  # a history of 2 beside single steps
        elif variant == 4:
            del changed[key]
        else:  # timestamps for another number of steps, maybe very many
            changed["timestamp"] = np.arange(int(rng.choice([0, 2, 3, 200_000])), dtype=float)
        data = frame_bytes("act", arrays=changed, request_id=rid)
        return FuzzFrame(kind, data, True, frozenset({"bad_observation"}), rid)
    if kind == "invalid_json":
        variant = int(rng.integers(7))
        if variant == 0:
            raw = b"\xff\xfe" + rng.bytes(int(rng.integers(0, 64)))  # not UTF-8
        elif variant == 6:  # nested deeper than any decoder recurses
            depth = int(rng.integers(2_000, 100_000))
            raw = b'{"type": "act", "fields": ' + b"[" * depth + b"]" * depth + b"}"
        elif variant == 1:
            text = json.dumps({"type": "act", "id": rid, "fields": {"seed": 1}})
            raw = text[: int(rng.integers(1, len(text)))].encode()  # cut JSON
        elif variant == 2:
            raw = json.dumps([["act"], 1, None][int(rng.integers(3))]).encode()  # not an object
        elif variant == 3:
            raw = json.dumps({"type": [None, 5, "", []][int(rng.integers(4))], "id": rid}).encode()
        elif variant == 4:
            raw = json.dumps({"type": "act", "id": ["x", True, 1.5][int(rng.integers(3))]}).encode()
        else:
            field = ("fields", "arrays")[int(rng.integers(2))]
            raw = json.dumps({"type": "act", "id": rid, field: "x"}).encode()
        return FuzzFrame(kind, _frame(raw), True, frozenset({"bad_header"}), rid)
    if kind == "nan_observation":
        return FuzzFrame(kind, poisoned, True, frozenset({"bad_observation"}), rid)
    if kind == "bad_fields":
        variant = int(rng.integers(4))
        if variant == 0:
            seed = (-1, "7", 2**64, True, 1.5)[int(rng.integers(5))]
            data = frame_bytes("act", {"seed": seed}, obs, rid)
        elif variant == 1:
            steps = (0, -3, 10**9, "4", 2.5)[int(rng.integers(5))]
            data = frame_bytes("act", {"num_inference_steps": steps}, obs, rid)
        elif variant == 2:
            data = frame_bytes("hello", {"session": (5, [], {"a": 1})[int(rng.integers(3))]},
                            request_id=rid)
        else:
            msg_type = ("fly", "ACT", "action", "error", " ")[int(rng.integers(5))]
            data = frame_bytes(msg_type, request_id=rid)
        return FuzzFrame(kind, data, True, frozenset({"bad_request", "unknown_type"}), rid)
    raise ValueError(f"unknown fuzz kind {kind!r}; known: {FUZZ_KINDS}")


@dataclass
class FuzzReport:
    """What the server did with the fuzzed frames: per kind, frames sent, answered by an
    error, and ended by the server closing the connection; the error codes it sent; and
    each frame it answered with anything but an expected error or never answered (hangs)."""

    sent: Counter = field(default_factory=Counter)
    answered: Counter = field(default_factory=Counter)
    closed: Counter = field(default_factory=Counter)
    codes: Counter = field(default_factory=Counter)
    ended_early: Counter = field(default_factory=Counter)  # the server closed first
    connections: int = 0
    problems: list[str] = field(default_factory=list)
    hangs: list[str] = field(default_factory=list)

    @classmethod
    def merged(cls, reports: list[FuzzReport]) -> FuzzReport:
        """One report of several (e.g. of fuzzing threads side by side)."""
        total = cls()
        for report in reports:
            for name in ("sent", "answered", "closed", "codes", "ended_early"):
                getattr(total, name).update(getattr(report, name))
            total.connections += report.connections
            total.problems += report.problems
            total.hangs += report.hangs
        return total


def reset_on_close(sock: socket.socket) -> None:
    """Make closing ``sock`` reset the connection (as a crashed peer's kernel may)."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))


def _read_until_closed(sock: socket.socket, replies: list | None = None) -> list[wire.Message]:
    """Every frame the server still sends before it closes the connection, appended to
    ``replies`` (TimeoutError when it neither sends nor closes within the socket's timeout)."""
    replies = [] if replies is None else replies
    while True:
        try:
            replies.append(wire.recv_message(sock))
        except (wire.ConnectionClosed, ConnectionResetError):
            return replies


def fuzz_server(
    address: tuple[str, int],
    obs: dict[str, np.ndarray],
    n_frames: int,
    rng: np.random.Generator,
    reply_timeout_s: float = 30.0,
) -> FuzzReport:
    """Send ``n_frames`` frames of :func:`fuzz_frame` (kinds drawn from ``rng``) and check how
    each was met: whole frames go on one connection while the server keeps it open; any
    other frame ends its connection (half-close or reset) and the server must answer with
    errors only and close. Any reply but an expected error, or none within
    ``reply_timeout_s``, is reported."""
    report = FuzzReport()
    sock = None

    def problem(frame: FuzzFrame, what: str) -> None:
        report.problems.append(f"{frame.kind} (request {frame.request_id}): {what}")

    def check(frame: FuzzFrame, reply: wire.Message) -> bool:
        """Whether ``reply`` is an expected error; True when it is fatal."""
        code = reply.fields.get("code")
        report.codes[code] += 1
        if reply.type != "error":
            problem(frame, f"answered {reply.type!r}, not an error")
        elif frame.codes is not None and code not in frame.codes:
            problem(frame, f"error {code!r} ({reply.fields.get('message')}), expected one of "
                           f"{sorted(frame.codes)}")
        elif frame.in_step and reply.id not in (frame.request_id, None):
            problem(frame, f"the reply answers request {reply.id}")
        return bool(reply.fields.get("fatal"))

    for _ in range(n_frames):
        frame = fuzz_frame(FUZZ_KINDS[int(rng.integers(len(FUZZ_KINDS)))], rng, obs)
        report.sent[frame.kind] += 1
        if sock is None:
            sock = socket.create_connection(address, timeout=reply_timeout_s)
            report.connections += 1
        try:
            sock.sendall(frame.data)
            if frame.reset:
                reset_on_close(sock)
                report.closed[frame.kind] += 1
            elif frame.in_step:
                fatal = check(frame, wire.recv_message(sock))
                report.answered[frame.kind] += 1
                if not fatal:
                    continue  # the connection goes on
                sock.shutdown(socket.SHUT_WR)  # the server closes it
                _read_until_closed(sock)
                report.closed[frame.kind] += 1
            else:
                sock.shutdown(socket.SHUT_WR)
                replies = _read_until_closed(sock)
                for reply in replies:
                    check(frame, reply)
                report.answered[frame.kind] += bool(replies)
                report.closed[frame.kind] += 1
        except TimeoutError:
            report.hangs.append(f"{frame.kind}: no reply within {reply_timeout_s} s")
        except OSError as exc:  # closed or reset by the server (ConnectionClosed included)
            if frame.in_step:
                problem(frame, f"the server closed the connection without a reply ({exc})")
            report.closed[frame.kind] += 1
            report.ended_early[frame.kind] += 1
        except wire.WireError as exc:
            problem(frame, f"the server's reply is not a valid frame: {exc.code}: {exc}")
        sock.close()
        sock = None
    if sock is not None:
        sock.close()
    return report


@dataclass
class SlowSend:
    """How the server met a slow sender: the frames it sent, the seconds from connecting
    until it closed the connection (None: still open when the sender gave up) and the bytes
    the sender got out."""

    replies: list[wire.Message]
    closed_after_s: float | None
    bytes_sent: int


def slow_sender(
    address: tuple[str, int],
    data: bytes,
    interval_s: float,
    give_up_s: float,
    opening: wire.Message | None = None,
) -> SlowSend:
    """Connect, send ``opening`` at once and read its reply (a well-behaved start, e.g. a
    ``hello``), then send ``data`` one byte every ``interval_s`` (``b""``: say nothing),
    never closing, until the server closes the connection or ``give_up_s`` pass."""
    began = time.monotonic()
    replies, sent = [], 0
    with socket.create_connection(address, timeout=give_up_s) as sock:
        if opening is not None:
            wire.send_message(sock, opening.type, opening.fields, opening.arrays, opening.id)
            replies.append(wire.recv_message(sock))
        while time.monotonic() - began < give_up_s:
            readable, _, _ = select.select([sock], [], [], interval_s)
            try:
                if readable:  # the server speaks only to refuse: read it all to its close
                    _read_until_closed(sock, replies)
                    return SlowSend(replies, time.monotonic() - began, sent)
                if sent < len(data):
                    sock.sendall(data[sent : sent + 1])
                    sent += 1
            except ConnectionError:
                return SlowSend(replies, time.monotonic() - began, sent)
            except TimeoutError:  # it sent something but neither closed nor went on
                break
    return SlowSend(replies, None, sent)
