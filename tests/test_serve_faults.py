"""Peers that stall, trickle, vanish mid-frame or outlive their server, on 127.0.0.1.

A connection must do its part within its deadlines (handshake, frame, idle) or be closed with
an error naming the deadline, while other clients are served; a client gone mid-frame leaves
its session for a reconnect; a client whose server restarts gets a clear error while the
server is down and a new session once it is back.
"""

import socket
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from serve_helpers import episode, step_obs, tiny_served_policy, wait_for

from diffpour.real_world.serving import frame_auth, wire
from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.fault_clients import frame_bytes, reset_on_close, slow_sender
from diffpour.real_world.serving.policy_client import PolicyClient, PolicyConnectionError
from diffpour.real_world.serving.server import PolicyServer

SECRET = "fault test secret, 16+ bytes"
HANDSHAKE_S = 1.5
GIVE_UP_S = 20.0  # a slow sender the server has not closed by then fails its test


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    return tiny_served_policy(tmp_path_factory.mktemp("faults"))


def refusals(replies) -> list[tuple]:
    return [(r.type, r.fields.get("code"), r.fields.get("fatal")) for r in replies]


@pytest.mark.parametrize("secret", [None, SECRET], ids=["loopback", "secret"])
def test_silent_and_trickling_peers_are_closed_at_the_handshake_deadline(served, secret):
    policy, shape_meta, rb = served
    # The first frame a client sends, one byte every 0.25 s: whole only after 17 s or more.
    first = (frame_bytes("auth", {"client_nonce": frame_auth.new_nonce().hex()}, request_id=1)
             if secret else frame_bytes("hello", request_id=1))
    config = ServerConfig(port=0, seed=7, secret=secret, max_connections=3,
                          handshake_timeout_s=HANDSHAKE_S, auth_timeout_s=3 * HANDSHAKE_S)
    with PolicyServer(policy, shape_meta, config) as server:
        address = server.address
        before = episode(address, rb, 0, secret=secret)
        wait_for(lambda: not server.connections.open_connections)
        with ThreadPoolExecutor(2) as pool:
            slow = [pool.submit(slow_sender, address, data, interval, GIVE_UP_S)
                    for data, interval in ((b"", 0.05), (first, 0.25))]
            meanwhile = episode(address, rb, 0, secret=secret)
            silent, trickling = (run.result() for run in slow)
        for peer in (silent, trickling):
            assert refusals(peer.replies) == [("error", "handshake_timeout", True)]
            assert f"handshake_timeout_s={HANDSHAKE_S}" in peer.replies[0].fields["message"]
            assert peer.closed_after_s is not None and peer.closed_after_s >= HANDSHAKE_S
        assert silent.bytes_sent == 0
        assert 0 < trickling.bytes_sent < len(first)
        assert "timed out in the frame prefix" in trickling.replies[0].fields["message"]
        np.testing.assert_array_equal(np.stack(meanwhile), np.stack(before))
        # Their slots are free again: max_connections clients at once.
        wait_for(lambda: not server.connections.open_connections)
        clients = [PolicyClient(*address, timeout=30.0, secret=secret) for _ in range(3)]
        assert all(client.hello()["session"] for client in clients)
        for client in clients:
            client.close()
        assert len(server.sessions) == 0  # the refused peers never got a session


def test_a_frame_trickled_after_the_handshake_is_cut_at_frame_timeout(served):
    policy, shape_meta, rb = served
    act = frame_bytes("act", arrays=step_obs(rb, 0), request_id=2)
    with PolicyServer(policy, shape_meta, ServerConfig(port=0, frame_timeout_s=1.0)) as server:
        peer = slow_sender(server.address, act, 0.05, GIVE_UP_S,
                           opening=wire.Message("hello", id=1))
        hello, refusal = peer.replies
        assert hello.type == "hello" and hello.id == 1
        assert refusals([refusal]) == [("error", "frame_timeout", True)]
        message = refusal.fields["message"]
        assert "frame not complete within frame_timeout_s=1.0 (timed out in the frame" in message
        assert peer.closed_after_s is not None and 0 < peer.bytes_sent < len(act)
        # The session it opened stays for a reconnect.
        wait_for(lambda: not server.connections.open_connections)
        assert len(server.sessions) == 1


def test_an_idle_connection_is_closed_and_the_client_resumes_its_session(served):
    policy, shape_meta, rb = served
    steps = [step_obs(rb, t) for t in range(3)]
    with PolicyServer(policy, shape_meta,
                      ServerConfig(port=0, seed=7, idle_timeout_s=1.0)) as server:
        with PolicyClient(*server.address, timeout=30.0) as quiet:
            expected = [quiet.act(step)[0] for step in steps]
        wait_for(lambda: not server.connections.open_connections)
        client = PolicyClient(*server.address, timeout=30.0)
        session = client.hello()["session"]
        first = [client.act(step)[0] for step in steps[:2]]
        # The server ended the idle connection.
        wait_for(lambda: not server.connections.open_connections)
        assert client.connected  # unnoticed until the next request
        actions, info = client.act(steps[2])
        assert client.reconnects == 1 and client.resumed and client.session == session
        assert info["history_steps"] == 3
        np.testing.assert_array_equal(np.stack([*first, actions]), np.stack(expected))
        client.close()


@pytest.mark.parametrize("how", ["half_close", "reset"])
def test_a_client_gone_mid_frame_leaves_its_session_for_a_reconnect(served, how):
    policy, shape_meta, rb = served
    steps = [step_obs(rb, t) for t in range(2)]
    with PolicyServer(policy, shape_meta, ServerConfig(port=0, seed=7)) as server:
        with PolicyClient(*server.address, timeout=30.0) as quiet:
            expected = [quiet.act(step)[0] for step in steps]
        with socket.create_connection(server.address, timeout=30.0) as sock:
            wire.send_message(sock, "hello", request_id=1)
            session = wire.recv_message(sock).fields["session"]
            wire.send_message(sock, "act", arrays=steps[0], request_id=2)
            first = wire.recv_message(sock).arrays["action"]
            act = frame_bytes("act", arrays=steps[1], request_id=3)
            sock.sendall(act[: len(act) // 2])
            if how == "reset":
                reset_on_close(sock)
            else:
                sock.shutdown(socket.SHUT_WR)
                assert refusals([wire.recv_message(sock)]) == [("error", "truncated_frame", True)]
        client = PolicyClient(*server.address, timeout=30.0)
        client.session = session  # the robot's process, restarted, resumes its session
        actions, info = client.act(steps[1])
        assert client.resumed and info["history_steps"] == 2
        np.testing.assert_array_equal(np.stack([first, actions]), np.stack(expected))
        client.close()
        assert server.connections.accepting


def test_a_server_restarted_mid_session(served):
    policy, shape_meta, rb = served
    steps = [step_obs(rb, t) for t in range(3)]
    old = PolicyServer(policy, shape_meta, ServerConfig(port=0, seed=7))
    host, port = old.start()
    client = PolicyClient(host, port, timeout=30.0)
    old_session = client.hello()["session"]
    client.act(steps[0])
    client.act(steps[1])
    with socket.create_connection((host, port), timeout=30.0) as bystander:
        wire.send_message(bystander, "hello", request_id=1)
        wire.recv_message(bystander)
        old.shutdown()
        notice = wire.recv_message(bystander)
    assert refusals([notice]) == [("error", "server_shutdown", True)]
    assert "shutting down" in notice.fields["message"]
    # Down: a clear error, nothing sent to a server that is not there.
    with pytest.raises(PolicyConnectionError, match=f"cannot connect to {host}:{port}"):
        client.act(steps[2])
    # Back on the same port: the next call connects again, to a new session.
    with PolicyServer(policy, shape_meta, ServerConfig(port=port, seed=7)) as new:
        actions, info = client.act(steps[2])
        assert client.reconnects == 1 and not client.resumed
        assert client.session != old_session and info["history_steps"] == 1
        with PolicyClient(*new.address, timeout=30.0) as fresh:
            expected, _ = fresh.act(steps[2])
        np.testing.assert_array_equal(actions, expected)
        client.close()


def test_deadline_settings_are_checked():
    for setting in ("handshake_timeout_s", "frame_timeout_s", "auth_timeout_s"):
        with pytest.raises(ValueError, match=f"{setting} must be > 0, found 0"):
            ServerConfig(**{setting: 0})
    with pytest.raises(ValueError, match="idle_timeout_s must be > 0 or None, found -1"):
        ServerConfig(idle_timeout_s=-1)
    assert ServerConfig(idle_timeout_s=None).idle_timeout_s is None
