"""The robot side's safety layer on a served policy: filtered targets, watchdog holds."""

import numpy as np
import pytest
import torch
from serve_helpers import step_obs, tiny_served_policy

from diffpour.model.common.normalizer import SingleFieldLinearNormalizer
from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.policy_client import PolicyClient
from diffpour.real_world.serving.safe_client import SafePolicyClient
from diffpour.real_world.serving.server import PolicyServer
from diffpour.safety.action_safety import ActionSafetyFilter

PERIOD = 0.1  # 10 Hz


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    return tiny_served_policy(tmp_path_factory.mktemp("safe_client"))


@pytest.fixture
def server(served):
    policy, shape_meta, _ = served
    with PolicyServer(policy, shape_meta, ServerConfig(port=0, seed=9, control_hz=10.0)) as srv:
        yield srv


def robot_for(server, **kwargs) -> SafePolicyClient:
    return SafePolicyClient(PolicyClient(*server.address, timeout=30.0), **kwargs)


def test_normalizer_counts_values_beyond_its_fitted_range():
    field = SingleFieldLinearNormalizer.create_fit(torch.tensor([[0.0, 10.0], [2.0, 30.0]]))
    # Ranges [0, 2] and [10, 30] map to [-1, 1]: a margin of 0.5 is a quarter of each range.
    x = torch.tensor([[2.4, 4.9], [-0.6, 30.0], [1.0, 36.0]])
    assert field.count_out_of_range(x, margin=0.5) == 3  # -0.6, 4.9, 36.0
    assert field.count_out_of_range(x, margin=0.0) == 4
    assert field.count_out_of_range(x, margin=10.0) == 0


def test_commands_are_the_policys_chunk_through_the_filter(server, served):
    _, _, rb = served
    obs = step_obs(rb, 2)
    with PolicyClient(*server.address, timeout=30.0) as plain:
        plain.reset()
        raw, info = plain.act(obs)
    assert info["obs_out_of_range"] == {"robot_state": 0, "joint_torque": 0}
    reference = ActionSafetyFilter()
    reference.reset(obs["robot_state"])
    expected = reference.filter_chunk(raw)
    robot = robot_for(server)
    robot.start(obs["robot_state"])
    assert robot.act(obs, obs_time=100.0) is None
    commands = [robot.command(now=100.0 + (k + 0.5) * PERIOD) for k in range(len(raw))]
    np.testing.assert_array_equal(np.stack([c.target for c in commands]), expected)
    assert not any(c.held for c in commands)
    # The untrained policy asks for big steps: the filter took them in.
    report = robot.report()
    assert report["safety"] == reference.report()
    assert report["safety"]["interventions"]["joint_step"] > 0
    # After the chunk's last period: hold, and say so.
    late = robot.command(now=100.0 + len(raw) * PERIOD + 0.01)
    assert late.held and late.reasons == ("chunk_expired",)
    np.testing.assert_array_equal(late.target, expected[-1])
    assert robot.report()["watchdog"]["holds"]["chunk_expired"] == 1
    robot.client.close()


def test_a_late_chunk_skips_the_steps_whose_time_has_passed(server, served):
    _, _, rb = served
    obs = step_obs(rb, 2)
    robot = robot_for(server, safety={"enabled": False})
    robot.start(obs["robot_state"])
    robot.act(obs, obs_time=50.0)
    chunk = robot._chunk.copy()
    first = robot.command(now=50.0 + 2.5 * PERIOD)  # steps 0 and 1 are past
    np.testing.assert_array_equal(first.target, chunk[2])
    again = robot.command(now=50.0 + 2.9 * PERIOD)  # the same period: the same target
    np.testing.assert_array_equal(again.target, chunk[2])
    assert robot.report()["watchdog"]["skipped_steps"] == 2
    # An observation older than the whole chunk: nothing of it is executed.
    robot.act(obs, obs_time=10.0)
    stale = robot.command(now=60.0)
    assert stale.held and stale.reasons == ("chunk_expired",)
    np.testing.assert_array_equal(stale.target, chunk[2])
    assert robot.report()["watchdog"]["skipped_steps"] == 2 + len(chunk)
    robot.client.close()


def test_the_watchdog_holds_position_and_says_why(server, served):
    _, _, rb = served
    obs = step_obs(rb, 2)
    robot = robot_for(server, deadline_s=0.3)
    robot.start(obs["robot_state"])
    here = robot.filter.last_target

    # The torque far outside what the policy was trained on.
    wild = dict(obs, joint_torque=np.full(14, 1e4, np.float32))
    assert robot.act(wild) == "torque_out_of_range"
    assert "14 joint_torque value(s) beyond the training range" in robot.last_hold

    # The server does not answer in time (its policy is busy).
    server.policy_lock.acquire()
    try:
        assert robot.act(obs) == "server_timeout"
        command = robot.command()
    finally:
        server.policy_lock.release()
    assert command.held and command.reasons == ("server_timeout",)
    np.testing.assert_array_equal(command.target, here)

    # The server refuses the observation.
    assert robot.act({k: v for k, v in obs.items() if k != "joint_torque"}) == "server_error"
    assert "missing key(s) ['joint_torque']" in robot.last_hold

    # The next good observation is served again (the connection comes back by itself).
    assert robot.act(obs) is None and not robot.command().held
    server.shutdown()
    assert robot.act(obs) == "server_unreachable"
    assert robot.command().reasons == ("server_unreachable",)
    holds = robot.report()["watchdog"]["holds"]
    assert holds == {"server_timeout": 1, "server_unreachable": 1, "server_error": 1,
                     "torque_out_of_range": 1, "chunk_expired": 0, "safety_stop": 0}
    assert robot.report()["watchdog"]["held_steps"] == 2


def test_stop_mode_drops_the_rest_of_the_chunk(server, served):
    _, _, rb = served
    obs = step_obs(rb, 2)
    robot = robot_for(server, safety={"mode": "stop"})
    robot.start(obs["robot_state"])
    robot.act(obs, obs_time=0.0)
    first = robot.command(now=0.05)
    assert first.held and "joint_step" in first.reasons  # the untrained policy jumps
    np.testing.assert_allclose(first.target, obs["robot_state"])
    after = robot.command(now=0.15)
    assert after.held and after.reasons == ("safety_stop",)
    assert robot.report()["watchdog"]["holds"]["safety_stop"] == 1
    robot.client.close()


def test_the_robot_and_the_policy_must_run_at_the_same_rate(server, served):
    _, _, rb = served
    robot = robot_for(server, safety={"control_hz": 20.0})
    with pytest.raises(ValueError, match="control_hz: expected 20.0, served 10.0"):
        robot.start(step_obs(rb, 0)["robot_state"])
    robot.client.close()
