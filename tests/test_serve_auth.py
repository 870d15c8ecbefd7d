"""Shared-secret authentication of the policy server, over real loopback sockets.

No test binds anything but 127.0.0.1: the refusal to serve other addresses without a secret
happens before the server binds, so it is checked on the constructor alone.
"""

import logging
import socket

import numpy as np
import pytest
from serve_helpers import step_obs, tiny_served_policy

from diffpour.real_world.serving import frame_auth, wire
from diffpour.real_world.serving.config import ServerConfig, is_loopback
from diffpour.real_world.serving.policy_client import (
    PolicyClient,
    PolicyConnectionError,
    PolicyServerError,
)
from diffpour.real_world.serving.server import PolicyServer

SECRET = "correct horse battery staple"


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    return tiny_served_policy(tmp_path_factory.mktemp("auth"))


@pytest.fixture
def server(served):
    policy, shape_meta, _ = served
    with PolicyServer(policy, shape_meta,
                      ServerConfig(port=0, seed=3, secret=SECRET, auth_timeout_s=1.0)) as srv:
        yield srv


def test_loopback_is_told_from_every_other_address():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("") and not is_loopback("::")
    with pytest.raises(ValueError, match="host 'no-such-host.invalid' does not resolve"):
        is_loopback("no-such-host.invalid")


@pytest.mark.parametrize("host", ["0.0.0.0", "", "::"])
def test_a_non_loopback_host_needs_a_secret_or_insecure(served, host, caplog):
    policy, shape_meta, _ = served
    with pytest.raises(ValueError, match=f"host={host!r} is not a loopback address: anyone .* "
                                         "shared secret .* or, on a network you trust, insecure"):
        PolicyServer(policy, shape_meta, ServerConfig(host=host))
    # Constructed, never started: nothing is bound.
    with_secret = PolicyServer(policy, shape_meta, ServerConfig(host=host, secret=SECRET))
    assert with_secret.secret == SECRET.encode()
    with caplog.at_level(logging.WARNING, logger="diffpour.real_world.serving"):
        insecure = PolicyServer(policy, shape_meta, ServerConfig(host=host, insecure=True))
    assert insecure.secret is None and insecure.address is None
    assert "without a secret (insecure=true)" in caplog.text


def test_a_short_secret_is_refused(served):
    policy, shape_meta, _ = served
    with pytest.raises(ValueError, match="at least 16 bytes, found 6"):
        PolicyServer(policy, shape_meta, ServerConfig(secret="hunter"))
    with pytest.raises(ValueError, match="at least 16 bytes, found 3"):
        PolicyClient(secret="abc")


def test_with_the_secret_a_client_is_served_as_without_one(server, served):
    policy, shape_meta, rb = served
    obs = step_obs(rb, 3)
    with PolicyClient(*server.address, timeout=10.0, secret=SECRET) as client:
        info = client.hello()
        assert info["authenticated"] is True
        tagged, _ = client.act(obs)
    with PolicyServer(policy, shape_meta, ServerConfig(port=0, seed=3)) as plain_server:
        with PolicyClient(*plain_server.address, timeout=10.0) as client:
            assert client.hello()["authenticated"] is False
            plain, _ = client.act(obs)
    np.testing.assert_array_equal(tagged, plain)


def test_a_client_without_the_secret_is_refused(server):
    client = PolicyClient(*server.address, timeout=10.0)
    with pytest.raises(PolicyServerError, match="requires a shared secret") as info:
        client.hello()
    assert info.value.code == "auth_required" and info.value.fatal and not client.connected


def test_a_client_with_another_secret_does_not_trust_the_server(server):
    client = PolicyClient(*server.address, timeout=10.0, secret="another secret, 16+ bytes")
    with pytest.raises(PolicyConnectionError, match="cannot prove it holds the shared secret"):
        client.hello()
    assert not client.connected


def test_a_client_with_a_secret_never_talks_to_a_server_without_one(served):
    policy, shape_meta, rb = served
    with PolicyServer(policy, shape_meta, ServerConfig(port=0)) as plain_server:
        client = PolicyClient(*plain_server.address, timeout=10.0, secret=SECRET)
        for _ in range(2):  # nor on the next call
            with pytest.raises(PolicyServerError, match="runs without a shared secret") as info:
                client.act(step_obs(rb, 0))
            assert info.value.code == "auth_unavailable" and not client.connected


class RawPeer:
    """A raw socket that speaks the handshake with ``secret`` (any bytes, right or wrong)."""

    def __init__(self, address, secret: bytes = SECRET.encode()):
        self.sock = socket.create_connection(address, timeout=10.0)
        nonce = frame_auth.new_nonce()
        wire.send_message(self.sock, "auth", {"client_nonce": nonce.hex()}, request_id=1)
        reply = wire.recv_message(self.sock)
        assert reply.type == "auth", reply.fields
        server_nonce = bytes.fromhex(reply.fields["server_nonce"])
        self.auth = frame_auth.FrameAuth(secret, nonce, server_nonce, side="client")
        self.receiver = frame_auth.FrameAuth(secret, nonce, server_nonce, side="client")
        # Tags as the server makes them: to rebuild the exact frames it sent.
        self.server = frame_auth.FrameAuth(secret, nonce, server_nonce, side="server")
        self.keys = (secret, nonce, server_nonce)

    def frame(self, msg_type, fields=None, arrays=None, request_id=2) -> bytes:
        buffers = wire.encode_message(msg_type, fields, arrays, request_id, auth=self.auth)
        return b"".join(bytes(b) for b in buffers)

    def reply(self) -> wire.Message:
        return wire.recv_message(self.sock, auth=self.receiver)

    def assert_refused(self, code: str) -> None:
        reply = self.reply()
        assert (reply.type, reply.fields["code"], reply.fields["fatal"]) == ("error", code, True)
        assert self.sock.recv(1) == b""  # and the server closed the connection

    def close(self):
        self.sock.close()


def test_frames_that_fail_their_tag_are_refused_and_the_connection_closed(server, served):
    _, _, rb = served
    address = server.address
    # Completing the handshake without the secret gets nothing served.
    peer = RawPeer(address, secret=b"x" * 32)
    peer.sock.sendall(peer.frame("hello"))
    reply = wire.recv_message(peer.sock)  # its error reply cannot be checked without the secret
    assert reply.fields["code"] == "bad_tag" and reply.fields["fatal"]
    peer.close()
    # Replayed, altered, reflected, or moved to another connection: each refused.
    peer = RawPeer(address)
    hello = peer.frame("hello")
    peer.sock.sendall(hello)
    assert peer.reply().type == "hello"
    peer.sock.sendall(hello)  # the same frame again
    peer.assert_refused("bad_tag")
    peer = RawPeer(address)
    act = bytearray(peer.frame("act", arrays=step_obs(rb, 0)))
    act[-100] ^= 1  # one bit of the payload
    peer.sock.sendall(bytes(act))
    peer.assert_refused("bad_tag")
    peer = RawPeer(address)
    peer.sock.sendall(peer.frame("hello"))
    answer = peer.reply()
    sent = wire.encode_message("hello", answer.fields, request_id=2, auth=peer.server)
    assert frame_auth.FrameAuth(*peer.keys, side="client").verify(sent[:-1], sent[-1])
    peer.sock.sendall(b"".join(bytes(b) for b in sent))  # the server's own frame, sent back
    peer.assert_refused("bad_tag")
    first, second = RawPeer(address), RawPeer(address)
    second.sock.sendall(first.frame("hello"))
    second.assert_refused("bad_tag")
    first.close()


def test_unauthenticated_peers_are_bounded_in_time_and_size(server):
    # No handshake within auth_timeout_s: closed.
    with socket.create_connection(server.address, timeout=10.0) as sock:
        reply = wire.recv_message(sock)
        assert reply.fields["code"] == "auth_timeout" and reply.fields["fatal"]
        assert sock.recv(1) == b""
    # A handshake, then no tagged frame within auth_timeout_s: closed.
    peer = RawPeer(server.address)
    peer.assert_refused("auth_timeout")
    # Before the handshake only a small frame is read.
    with socket.create_connection(server.address, timeout=10.0) as sock:
        sock.sendall(wire.PREFIX.pack(wire.MAGIC, wire.PROTOCOL_VERSION, 2, 100_000) + b"{}")
        reply = wire.recv_message(sock)
        assert reply.fields["code"] == "frame_too_large" and "65536" in reply.fields["message"]
    # A bad nonce is named.
    with socket.create_connection(server.address, timeout=10.0) as sock:
        wire.send_message(sock, "auth", {"client_nonce": "abc"}, request_id=4)
        reply = wire.recv_message(sock)
        assert (reply.id, reply.fields["code"]) == (4, "bad_request")
        assert "'client_nonce' must be 32 bytes in hex, found 'abc'" in reply.fields["message"]
    # None of them got a session.
    assert len(server.sessions) == 0
