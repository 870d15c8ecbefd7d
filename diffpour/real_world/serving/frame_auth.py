"""Shared-secret authentication of policy-server connections: a handshake, then an
HMAC-SHA256 tag on every frame.

    client -> server  auth {"client_nonce": hex}                        (plain frame)
    server -> client  auth {"server_nonce": hex, "proof": hex}          (plain frame)
    from then on, every frame both ways is followed by its 32-byte tag

    key   = HMAC-SHA256(secret, LABEL | client_nonce | server_nonce)    fresh per connection
    proof = HMAC-SHA256(key, "server proof")                            the server knows it
    tag   = HMAC-SHA256(key, direction | sequence number | frame)       per frame

The secret itself never travels. The client checks the proof before it sends anything that
matters (a robot must not take actions from a server that merely answers on the port); the
server serves nothing until a frame with a valid tag arrived. A frame replayed, reordered,
reflected back to its sender, altered, or taken from another connection fails its tag, and the
connection is closed. Frames are not encrypted: observations and actions are not secret, who
sent them is.

Why not TLS with a pre-shared key: Python's ``ssl`` offers TLS-PSK only from Python 3.13,
and certificate-based TLS needs a certificate authority on the workstation and the robot.
HMAC over the existing frames needs nothing but the standard library and one shared string.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import struct
from collections.abc import Iterable

LABEL = b"diffpour policy server v1"
MIN_SECRET_BYTES = 16
NONCE_BYTES = 32
TAG_BYTES = hashlib.sha256().digest_size
SIDES = ("client", "server")
_SEQUENCE = struct.Struct("!Q")


def check_secret(secret: str | bytes) -> bytes:
    """The secret as bytes; refuses one too short to resist guessing."""
    raw = secret.encode("utf-8") if isinstance(secret, str) else bytes(secret)
    if len(raw) < MIN_SECRET_BYTES:
        raise ValueError(
            f"the shared secret must be at least {MIN_SECRET_BYTES} bytes, found {len(raw)} "
            "(make one with: python -c 'import secrets; print(secrets.token_urlsafe(32))')"
        )
    return raw


def new_nonce() -> bytes:
    return secrets.token_bytes(NONCE_BYTES)


def parse_nonce(value: object, name: str) -> bytes:
    """A nonce received as hex; ValueError naming the field when it is not one."""
    try:
        nonce = bytes.fromhex(value) if isinstance(value, str) else b""
    except ValueError:
        nonce = b""
    if len(nonce) != NONCE_BYTES:
        raise ValueError(f"'{name}' must be {NONCE_BYTES} bytes in hex, found {value!r}")
    return nonce


class FrameAuth:
    """Tags of one connection's frames, seen from ``side`` ("client" or "server")."""

    def __init__(self, secret: bytes, client_nonce: bytes, server_nonce: bytes, side: str):
        if side not in SIDES:
            raise ValueError(f"side must be one of {SIDES}, found {side!r}")
        self._key = hmac.digest(secret, LABEL + client_nonce + server_nonce, "sha256")
        self._send_direction = side.encode()
        self._recv_direction = SIDES[1 - SIDES.index(side)].encode()
        self._sent = 0
        self._received = 0

    def proof(self) -> bytes:
        """What the server sends to show it holds the same secret."""
        return hmac.digest(self._key, b"server proof", "sha256")

    def check_proof(self, proof_hex: object) -> bool:
        try:
            proof = bytes.fromhex(proof_hex) if isinstance(proof_hex, str) else b""
        except ValueError:
            return False
        return hmac.compare_digest(proof, self.proof())

    def _tag(self, direction: bytes, sequence: int, buffers: Iterable) -> bytes:
        mac = hmac.new(self._key, direction + _SEQUENCE.pack(sequence), "sha256")
        for buffer in buffers:
            mac.update(buffer)
        return mac.digest()

    def sign(self, buffers: Iterable) -> bytes:
        """The tag of the next frame sent (its buffers in order)."""
        tag = self._tag(self._send_direction, self._sent, buffers)
        self._sent += 1
        return tag

    def verify(self, buffers: Iterable, tag: bytes) -> bool:
        """Whether ``tag`` is that of the next frame expected from the other side."""
        ok = hmac.compare_digest(tag, self._tag(self._recv_direction, self._received, buffers))
        self._received += ok
        return ok
