"""The servo replay recovers the load torque of a moving arm from its 10 Hz recording, where
the gravity residual and 10 Hz inverse dynamics cannot (one simulated iiwa, a few seconds)."""

import numpy as np
import pytest
from force_helpers import arm_targets, record_arm

from diffpour.force.gravity import ArmModel
from diffpour.force.servo import ServoRecording, ServoReplay

PAYLOAD = 0.3  # [kg] at the TCP
SKIP = 2  # the first periods start from the settled sag, which the replay does not know


def _rms(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(x[SKIP:] ** 2, axis=0))


def _replay(q, tau, targets, interpolate: bool, payload: float) -> np.ndarray:
    replay = ServoReplay(ArmModel(), ServoRecording(interpolate_targets=interpolate))
    replay.reset(q[0], tau[0], 1.0)
    loads = [replay.update(q[t], tau[t], targets[t - 1], 1.0, payload) for t in range(1, len(q))]
    return np.array([loads[0], *loads])


@pytest.fixture(scope="module")
def held_targets():
    q, tau, targets, weight = record_arm(arm_targets(24, amplitude=0.1), payload=PAYLOAD)
    return q, tau, targets, weight


def test_replay_of_held_targets_recovers_the_payload_torque(held_targets):
    q, tau, targets, weight = held_targets
    error = _rms(_replay(q, tau, targets, False, PAYLOAD) - weight)
    assert np.all(error < 0.15), error  # friction (0.1 Nm) is what stays
    # the servo's transient inside each period is what the gravity residual keeps
    gravity = tau - ArmModel().gravity_torque(q, np.ones(len(q)))
    assert _rms(gravity - weight)[1] > 2.0


def test_carrying_the_payload_removes_its_inertia(held_targets):
    q, tau, targets, weight = held_targets
    carried = _rms(_replay(q, tau, targets, False, PAYLOAD) - weight)
    ignored = _rms(_replay(q, tau, targets, False, 0.0) - weight)
    assert carried[3] < 0.5 * ignored[3]


def test_interpolated_targets_need_the_recordings_setting():
    q, tau, targets, weight = record_arm(arm_targets(20, amplitude=0.1), payload=PAYLOAD,
                                         interpolate=True)
    right = _rms(_replay(q, tau, targets, True, PAYLOAD) - weight)
    wrong = _rms(_replay(q, tau, targets, False, PAYLOAD) - weight)
    assert np.all(right[:4] < 0.15), right
    assert wrong[1] > 3 * right[1]


def test_estimate_runs_the_episode_without_a_payload(held_targets):
    q, tau, targets, _ = held_targets
    estimate = ServoReplay(ArmModel()).estimate(q, tau, targets, np.ones(len(q)))
    assert estimate.shape == q.shape and np.all(np.isnan(estimate[0]))
    expected = _replay(q, tau, targets, False, 0.0)
    np.testing.assert_allclose(estimate[1:], expected[1:], atol=1e-9)


def test_bad_input_is_refused():
    replay = ServoReplay(ArmModel())
    with pytest.raises(RuntimeError, match="before reset"):
        replay.update(np.zeros(7), np.zeros(7), np.zeros(7))
    replay.reset(np.zeros(7), np.zeros(7))
    with pytest.raises(ValueError, match="target must be 7"):
        replay.update(np.zeros(7), np.zeros(7), np.zeros(6))
    with pytest.raises(ValueError, match="payload"):
        replay.update(np.zeros(7), np.zeros(7), np.zeros(7), payload=-1.0)
    with pytest.raises(ValueError, match="both be"):
        replay.estimate(np.zeros((3, 7)), np.zeros((3, 6)), np.zeros((3, 7)))
    with pytest.raises(ValueError, match="lowpass_hz"):
        ServoRecording(lowpass_hz=0.0)
