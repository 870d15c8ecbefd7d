"""A session belongs to one connection: another one cannot resume or change it mid-request."""

import threading

import numpy as np
import pytest
import torch
from serve_helpers import CAMERAS, IMAGE_HW, step_obs, tiny_served_policy, wait_for

from diffpour.dataset.obs_adapter import frames_to_tensor
from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.policy_client import PolicyClient, PolicyServerError
from diffpour.real_world.serving.server import PolicyServer


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    return tiny_served_policy(tmp_path_factory.mktemp("sessions"))


def direct_action(policy, steps, seed):
    batch = {}
    for key in (*CAMERAS, "robot_state", "joint_torque"):
        values = np.stack([s[key] for s in steps])
        batch[key] = (frames_to_tensor(values, IMAGE_HW) if key in CAMERAS
                      else torch.from_numpy(values.astype(np.float32)))[None]
    out = policy.predict_action(batch, generator=torch.Generator().manual_seed(seed))
    return out["action"][0].numpy()


def in_thread(results: dict, name: str, call) -> threading.Thread:
    def run():
        try:
            results[name] = call()
        except Exception as exc:  # checked by the test
            results[name] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_resume_from_another_connection_waits_for_the_request_in_progress(served):
    policy, shape_meta, rb = served
    steps = [step_obs(rb, t) for t in range(4)]
    with PolicyServer(policy, shape_meta, ServerConfig(port=0)) as server:
        first = PolicyClient(*server.address, timeout=30.0)
        first.hello()
        first.act(steps[0])
        session = server.sessions._sessions[first.session]
        second = PolicyClient(*server.address, timeout=30.0)
        second.session = first.session  # a reconnect that resumes the session
        results = {}
        server.policy_lock.acquire()  # the next prediction waits: a request in progress
        try:
            in_thread(results, "first", lambda: first.act(steps[1], seed=1))
            wait_for(lambda: session.n_received == 2)  # its observation is in the history
            resume = in_thread(results, "second",
                               lambda: (second.hello(), second.act(steps[2], seed=2)))
            resume.join(1.0)
            # Neither taken over nor changed while the first connection's request runs.
            assert "second" not in results, results.get("second")
            assert session.n_received == 2
        finally:
            server.policy_lock.release()
        wait_for(lambda: "first" in results and "second" in results)
        actions, info = results["first"]
        assert info["history_steps"] == 2
        np.testing.assert_array_equal(actions, direct_action(policy, steps[:1] + steps[:2], 1))
        hello, (actions, info) = results["second"]
        assert hello["resumed"] and hello["history_steps"] == 2
        # The resumed history goes on from the first connection's last step.
        np.testing.assert_array_equal(actions, direct_action(policy, steps[:3], 2))
        # The connection it was taken from is refused from now on.
        with pytest.raises(PolicyServerError, match="resumed by another connection") as err:
            first.act(steps[3])
        assert err.value.code == "session_taken" and err.value.fatal
        second.close()
