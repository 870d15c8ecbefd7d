"""A small real policy served on an ephemeral loopback port, driven by PolicyClient."""

import json
import socket
import threading

import numpy as np
import pytest
import torch
from serve_helpers import CAMERAS, IMAGE_HW, step_obs, tiny_served_policy

from diffpour.dataset.obs_adapter import frames_to_tensor
from diffpour.real_world.serving import wire
from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.policy_client import (
    PolicyClient,
    PolicyConnectionError,
    PolicyServerError,
)
from diffpour.real_world.serving.server import PolicyServer


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    return tiny_served_policy(tmp_path_factory.mktemp("serve"))


@pytest.fixture
def server(served):
    policy, shape_meta, _ = served
    with PolicyServer(policy, shape_meta, ServerConfig(port=0, control_hz=10.0)) as srv:
        yield srv


def direct_action(policy, steps: list[dict], seed: int) -> np.ndarray:
    """predict_action on the same observation history, called in process."""
    batch = {}
    for key in (*CAMERAS, "robot_state", "joint_torque"):
        values = np.stack([s[key] for s in steps])
        tensor = (
            frames_to_tensor(values, IMAGE_HW) if key in CAMERAS
            else torch.from_numpy(values.astype(np.float32))
        )
        batch[key] = tensor[None]
    generator = torch.Generator().manual_seed(seed)
    return policy.predict_action(batch, generator=generator)["action"][0].numpy()


def client_for(server, **kwargs) -> PolicyClient:
    host, port = server.address
    return PolicyClient(host, port, timeout=kwargs.pop("timeout", 10.0), **kwargs)


def test_hello_describes_the_policy(server, served):
    _, shape_meta, _ = served
    with client_for(server) as client:
        info = client.hello()
        assert info["shape_meta"] == shape_meta
        assert (info["n_obs_steps"], info["n_action_steps"], info["horizon"]) == (3, 6, 8)
        assert info["control_hz"] == 10.0 and info["action_dim"] == 16
        assert info["num_inference_steps"] == 4
        assert info["obs_format"]["camera_1"] == {"type": "rgb", "dtype": "uint8",
                                                  "shape": [24, 32, 3]}
        assert info["obs_format"]["joint_torque"]["shape"] == [14]
        assert info["session"] and info["resumed"] is False
        client.check_compatible(shape_meta, n_obs_steps=3, n_action_steps=6, control_hz=10.0)
        other = json.loads(json.dumps(shape_meta))
        other["obs"]["robot_state"]["shape"] = [14]
        with pytest.raises(ValueError, match=r"'robot_state': expected shape \[14\], served "
                                             r"\[16\].*n_action_steps: expected 8, served 6"):
            client.check_compatible(other, n_action_steps=8)


def test_actions_equal_a_direct_predict_action_call(server, served):
    policy, _, rb = served
    steps = [step_obs(rb, t) for t in range(5)]
    with client_for(server) as client:
        # One step per control cycle: the first step is repeated until 3 have arrived.
        actions, info = client.act(steps[0], seed=11)
        assert actions.shape == (6, 16) and actions.dtype == np.float32
        np.testing.assert_array_equal(actions, direct_action(policy, [steps[0]] * 3, seed=11))
        assert info["obs_timestamp"] == float(rb["timestamp"][0])
        assert info["history_steps"] == 1 and info["inference_ms"] > 0
        assert info["round_trip_ms"] >= info["server_ms"] >= info["inference_ms"]
        for t in (1, 2, 3):
            actions, info = client.act(steps[t], seed=12)
        np.testing.assert_array_equal(actions, direct_action(policy, steps[1:4], seed=12))
        assert info["history_steps"] == 3
        assert info["obs_timestamp"] == float(rb["timestamp"][3])

        # A whole history replaces the server's one.
        history = {k: np.stack([s[k] for s in steps[:2]]) for k in steps[0]}
        actions, info = client.act(history, seed=13, return_action_pred=True)
        np.testing.assert_array_equal(
            actions, direct_action(policy, [steps[0], steps[0], steps[1]], seed=13)
        )
        assert info["action_pred"].shape == (8, 16)
        np.testing.assert_array_equal(info["action_pred"][2:8], actions)

        # reset: the next step starts a new history; extra keys are ignored and listed.
        client.reset()
        extra = dict(steps[4], ee_wrench=np.zeros(12, np.float32))
        actions, info = client.act(extra, seed=14)
        np.testing.assert_array_equal(actions, direct_action(policy, [steps[4]] * 3, seed=14))
        assert info["ignored_keys"] == ["ee_wrench"] and info["history_steps"] == 1

        # Fewer denoising steps per request change the sample.
        fewer, info = client.act(steps[4], seed=14, num_inference_steps=1)
        assert info["num_inference_steps"] == 1
        assert not np.array_equal(fewer, actions)


def test_server_seed_makes_sessions_reproducible(served):
    policy, shape_meta, rb = served
    obs = step_obs(rb, 2)
    with PolicyServer(policy, shape_meta, ServerConfig(port=0, seed=5)) as srv:
        with client_for(srv) as first, client_for(srv) as second:
            a1, _ = first.act(obs)
            a2, _ = first.act(obs)
            b1, _ = second.act(obs)
            first.reset()
            c1, _ = first.act(obs)
    assert not np.array_equal(a1, a2)  # the session's generator advances
    np.testing.assert_array_equal(a1, b1)
    np.testing.assert_array_equal(a1, c1)


def test_bad_observations_get_error_replies_naming_the_problem(server, served):
    _, _, rb = served
    good = step_obs(rb, 0)
    cases = [
        ({k: v for k, v in good.items() if k != "joint_torque"},
         r"missing key\(s\) \['joint_torque'\] \(expected 'joint_torque' float32 \(14\)\)"),
        (dict(good, camera_2=good["camera_2"][:, :16]),
         r"'camera_2': expected shape \(24, 32, 3\) \(one step\) or \(T, 24, 32, 3\) "
         r"\(a history\), found \(24, 16, 3\)"),
        (dict(good, camera_0=good["camera_0"].astype(np.float32) / 255),
         "rgb frames must be uint8 .* found dtype float32"),
        (dict(good, robot_state=np.full(16, np.nan, np.float32)), "'robot_state' holds NaN"),
        (dict(good, robot_state=np.stack([good["robot_state"]] * 2)), "same number of steps"),
    ]
    with client_for(server) as client:
        for obs, match in cases:
            with pytest.raises(PolicyServerError, match=match) as info:
                client.act(obs)
            assert info.value.code == "bad_observation" and not info.value.fatal
        with pytest.raises(PolicyServerError, match="'num_inference_steps' must be an integer"):
            client.act(good, num_inference_steps=0)
        client.act(dict(good, timestamp=np.float64(5.0)))
        with pytest.raises(PolicyServerError, match="older than the last one") as info:
            client.act(dict(good, timestamp=np.float64(4.0)))
        assert info.value.code == "stale_observation"
        # The same connection still serves.
        actions, _ = client.act(dict(good, timestamp=np.float64(6.0)))
        assert actions.shape == (6, 16)


def recv_reply(sock) -> wire.Message:
    sock.settimeout(10.0)
    return wire.recv_message(sock)


def test_malformed_frames_get_error_replies_and_the_server_stays_up(server, served):
    _, _, rb = served
    address = server.address
    # Bad JSON header in an intact frame: error reply, the connection goes on.
    with socket.create_connection(address, timeout=10.0) as sock:
        bad = b"{broken"
        sock.sendall(wire.PREFIX.pack(wire.MAGIC, wire.PROTOCOL_VERSION, len(bad), 0) + bad)
        reply = recv_reply(sock)
        assert reply.type == "error" and reply.fields["code"] == "bad_header"
        assert reply.fields["fatal"] is False
        wire.send_message(sock, "hello", request_id=2)
        reply = recv_reply(sock)
        assert (reply.type, reply.id, reply.fields["n_action_steps"]) == ("hello", 2, 6)
        # Unknown dtype: error reply, connection kept.
        spec = {"name": "robot_state", "dtype": "complex128", "shape": [1], "nbytes": 16}
        header = json.dumps({"type": "act", "id": 3, "arrays": [spec]}).encode()
        sock.sendall(wire.PREFIX.pack(wire.MAGIC, 1, len(header), 16) + header + b"\0" * 16)
        reply = recv_reply(sock)
        assert (reply.id, reply.fields["code"]) == (3, "bad_array")
        assert "unknown dtype 'complex128'" in reply.fields["message"]
        # Well-formed frames with bad requests: error replies naming the problem.
        wire.send_message(sock, "jump", request_id=4)
        reply = recv_reply(sock)
        assert (reply.id, reply.fields["code"]) == (4, "unknown_type")
        assert "unknown message type 'jump'" in reply.fields["message"]
        wire.send_message(sock, "act", {"seed": -1}, step_obs(rb, 0), request_id=5)
        reply = recv_reply(sock)
        assert (reply.id, reply.fields["code"]) == (5, "bad_request")
        assert "'seed' must be an integer in [0, " in reply.fields["message"]
        assert reply.fields["fatal"] is False

    # Wrong magic: fatal error reply, then the server closes the connection.
    with socket.create_connection(address, timeout=10.0) as sock:
        sock.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        reply = recv_reply(sock)
        assert reply.fields["code"] == "bad_magic" and reply.fields["fatal"] is True
        assert sock.recv(1) == b""

    # Oversized: refused from the prefix alone, nothing more is read.
    with socket.create_connection(address, timeout=10.0) as sock:
        sock.sendall(wire.PREFIX.pack(wire.MAGIC, 1, 2, 1 << 40) + b"{}")
        reply = recv_reply(sock)
        assert reply.fields["code"] == "frame_too_large" and reply.fields["fatal"]
        assert f"max_frame_bytes={server.config.max_frame_bytes}" in reply.fields["message"]

    # Truncated: the peer half-closes mid-frame and still reads the reply.
    with socket.create_connection(address, timeout=10.0) as sock:
        frame = b"".join(
            bytes(b) for b in wire.encode_message("act", arrays=step_obs(rb, 0), request_id=9)
        )
        sock.sendall(frame[: len(frame) // 2])
        sock.shutdown(socket.SHUT_WR)
        reply = recv_reply(sock)
        assert reply.fields["code"] == "truncated_frame"
        assert "connection closed in the frame payload" in reply.fields["message"]

    # The next client is served as usual.
    with client_for(server) as client:
        actions, _ = client.act(step_obs(rb, 1))
        assert actions.shape == (6, 16)


def test_oversized_request_from_the_client_and_reconnect_resumes_the_session(served):
    policy, shape_meta, rb = served
    steps = [step_obs(rb, t) for t in range(4)]
    with PolicyServer(policy, shape_meta, ServerConfig(port=0, max_frame_bytes=64 * 1024)) as srv:
        client = client_for(srv)
        client.hello()
        session = client.session
        client.act(steps[0])
        client.act(steps[1])
        big = dict(steps[2], debug=np.zeros(100_000, np.uint8))
        with pytest.raises(PolicyServerError, match="exceeds max_frame_bytes=65536") as info:
            client.act(big)
        assert info.value.fatal and not client.connected
        # The next call reconnects and resumes the session with its history.
        actions, info = client.act(steps[2], seed=3)
        assert client.session == session and client.resumed
        assert info["history_steps"] == 3
        np.testing.assert_array_equal(actions, direct_action(policy, steps[:3], seed=3))
        client.close()


def test_two_clients_concurrently_keep_their_own_histories(server, served):
    policy, _, rb = served
    episodes = {
        0: [step_obs(rb, t) for t in range(4)],
        1: [step_obs(rb, t) for t in (20, 22, 24, 26)],
    }
    results, errors = {}, []

    def robot(i: int) -> None:
        try:
            with client_for(server) as client:
                for step in episodes[i]:
                    actions, info = client.act(step, seed=100 + i)
                results[i] = (actions, info)
        except Exception as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=robot, args=(i,)) for i in episodes]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    for i, steps in episodes.items():
        actions, info = results[i]
        np.testing.assert_array_equal(actions, direct_action(policy, steps[1:], seed=100 + i))
        assert info["obs_timestamp"] == float(steps[-1]["timestamp"])
    assert results[0][1]["session"] != results[1][1]["session"]


def test_shutdown_closes_connections_and_the_port(served):
    policy, shape_meta, rb = served
    srv = PolicyServer(policy, shape_meta, ServerConfig(port=0)).__enter__()
    client = client_for(srv, timeout=5.0)
    client.act(step_obs(rb, 0))
    srv.shutdown()
    assert srv.stopped and not srv.connections.open_connections
    with pytest.raises(PolicyConnectionError):
        client.act(step_obs(rb, 1))
    with pytest.raises(PolicyConnectionError, match="cannot connect"):
        client.act(step_obs(rb, 1))


def test_connections_beyond_the_limit_are_refused_with_a_reason(served):
    policy, shape_meta, rb = served
    with PolicyServer(policy, shape_meta, ServerConfig(port=0, max_connections=1)) as srv:
        with client_for(srv) as first:
            first.hello()
            with pytest.raises(PolicyServerError, match="max_connections") as info:
                client_for(srv).hello()
            assert info.value.code == "server_busy" and info.value.fatal
            assert first.act(step_obs(rb, 0))[0].shape == (6, 16)


def test_server_refuses_a_config_that_does_not_fit_the_policy(served):
    policy, shape_meta, _ = served
    with pytest.raises(ValueError, match=r"num_inference_steps must be in \[1, 100\], found 0"):
        PolicyServer(policy, shape_meta, ServerConfig(num_inference_steps=0))
    other = {"obs": {"camera_0": shape_meta["obs"]["camera_0"]}, "action": shape_meta["action"]}
    with pytest.raises(ValueError, match="differ from the policy's"):
        PolicyServer(policy, other)
