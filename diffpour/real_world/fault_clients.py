"""Misbehaving clients of the policy server, for its fault and load tests and benchmark.

Each kind opens one connection, sends what such a peer would send, half-closes, and reads
until the server closes the connection or goes quiet; :func:`bad_client` returns the frames it
got back.
"""

from __future__ import annotations

import json
import socket
import time

import numpy as np

from diffpour.real_world import frame_auth, wire

BAD_KINDS = (
    "random_bytes",    # noise: not even the magic
    "http_request",    # someone's browser or scanner
    "huge_prefix",     # a length prefix announcing a terabyte
    "bad_json",        # an intact frame whose header is not JSON
    "truncated",       # half a frame, then the connection closes
    "connect_close",   # a port scan
    "wrong_secret",    # the handshake, then frames tagged with another secret
)


def _frame(header: bytes, payload: bytes = b"", payload_len: int | None = None) -> bytes:
    n = len(payload) if payload_len is None else payload_len
    return wire.PREFIX.pack(wire.MAGIC, wire.PROTOCOL_VERSION, len(header), n) + header + payload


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
        return b"".join(bytes(b) for b in wire.encode_message("hello", auth=auth))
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
