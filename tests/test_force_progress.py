"""Held mass of both arms, poured fraction and rho from joint torques, step by step: on
synthetic torques of a held still pour (gravity load) and on a moving arm (servo replay)."""

from types import SimpleNamespace

import numpy as np
import pytest
from force_helpers import arm_targets, record_arm

from diffpour.common.schema import COMMAND_OFFSET, arm_joint_slice, gripper_column
from diffpour.force.evaluation import held_mass_errors, progress_config_for
from diffpour.force.gravity import default_model
from diffpour.force.load import load_torque
from diffpour.force.progress import ProgressConfig, ProgressTracker, pour_progress
from diffpour.force.servo import ServoRecording
from diffpour.sim.collect import TORQUE_RECORDING_KEY

CONTAINER = 0.12
FILL = 0.24
LEFT_Q = np.array([0.3, 0.6, -0.2, -1.4, 0.2, 0.8, 0.1])
RIGHT_Q = np.array([-0.3, 0.6, 0.2, -1.4, -0.2, 0.8, -0.1])


def _weight_torque(arm: str, q: np.ndarray, mass: float) -> np.ndarray:
    arm_model = default_model().arms[arm]
    return arm_model.gravity_torque(q, 1.0) + mass * arm_model.gravity * (
        arm_model.point_jacobians(q)[0][2])


def synthetic_pour(n: int = 120, contact: slice = slice(0, 0)):
    """Both arms held still; the left lifts the filled source at step 10 and pours it into
    the right's target between steps 60 and 90; ``contact`` adds a force that is no weight."""
    left = np.where(np.arange(n) < 10, 0.0, CONTAINER + FILL * np.clip(
        (90 - np.arange(n)) / 30, 0, 1))
    right = CONTAINER + FILL * np.clip((np.arange(n) - 60) / 30, 0, 1)
    state = np.zeros((n, 16))
    state[:, arm_joint_slice("left")] = LEFT_Q
    state[:, arm_joint_slice("right")] = RIGHT_Q
    state[:, gripper_column("left")] = (np.arange(n) >= 8).astype(float)
    state[:, gripper_column("right")] = 1.0
    torque = np.array([np.concatenate([_weight_torque("left", LEFT_Q, m_l),
                                       _weight_torque("right", RIGHT_Q, m_r)])
                       for m_l, m_r in zip(left, right, strict=True)])
    torque[contact, :7] += np.array([1.5, -2.0, 0.5, 1.0, -0.5, 0.8, 0.3])
    episode = {"robot_state": state, "joint_torque": torque, "action": state.copy()}
    return episode, left, right


CFG = ProgressConfig(load="gravity", window=1, reference_delay_s=0.5, reference_s=0.5,
                     source_container_mass=CONTAINER, target_container_mass=CONTAINER)


def test_held_masses_fill_fraction_and_rho_of_a_still_pour():
    episode, left, right = synthetic_pour()
    progress = pour_progress(episode, CFG)
    np.testing.assert_allclose(progress.held_mass[:, 0], left, atol=2e-3)
    np.testing.assert_allclose(progress.held_mass[:, 1], right, atol=2e-3)
    assert progress.fill_mass == pytest.approx(FILL, abs=2e-3)
    assert progress.reference == (15, 20)  # lift at 10, 0.5 s later, 0.5 s long
    truth = (right - CONTAINER) / FILL
    after = np.arange(len(truth)) >= progress.reference[1]
    np.testing.assert_allclose(progress.poured_fraction[after], truth[after], atol=0.01)
    assert np.all(progress.poured_fraction[: progress.reference[1] - 1] == 0)
    np.testing.assert_allclose(progress.rho[after], left[after] / (CONTAINER + FILL),
                               atol=0.01)
    assert np.isnan(progress.rho[0])


def test_a_force_that_is_no_weight_is_not_measured():
    contact = slice(70, 80)
    episode, left, _ = synthetic_pour(contact=contact)
    progress = pour_progress(episode, CFG)
    assert not progress.measured[contact, 0].any()
    assert progress.measured[contact, 1].all()
    np.testing.assert_allclose(progress.held_mass[contact, 0], left[69], atol=2e-3)
    assert progress.held_mass[85, 0] == pytest.approx(left[85], abs=2e-3)


def test_an_open_gripper_holds_nothing():
    episode, _, _ = synthetic_pour()
    progress = pour_progress(episode, CFG)
    assert np.all(progress.held_mass[:8, 0] == 0)
    assert not progress.measured[:8, 0].any()


def test_the_estimate_uses_no_later_step():
    episode, _, _ = synthetic_pour()
    cut = 75
    early = {k: v[:cut] for k, v in episode.items()}
    early["joint_torque"] = early["joint_torque"].copy()
    full = pour_progress(episode, CFG)
    changed = dict(episode, joint_torque=episode["joint_torque"].copy())
    changed["joint_torque"][cut:] += 3.0
    later = pour_progress(changed, CFG)
    np.testing.assert_array_equal(full.held_mass[:cut], later.held_mass[:cut])
    np.testing.assert_array_equal(full.poured_fraction[:cut], later.poured_fraction[:cut])
    np.testing.assert_array_equal(pour_progress(early, CFG).held_mass, full.held_mass[:cut])


def test_servo_replay_weighs_a_moving_arm():
    n = 30
    q, tau, targets, _ = record_arm(arm_targets(n, amplitude=0.1), payload=0.3)
    q_empty, tau_empty, _, _ = record_arm(arm_targets(n, amplitude=0.1), payload=0.0)
    state = np.zeros((n, 16))
    state[:, :7], state[:, 7:14] = q, q_empty
    state[:, 14:] = 1.0
    action = state.copy()
    action[:, :7], action[:, 7:14] = targets, targets
    episode = {"robot_state": state, "joint_torque": np.hstack([tau, tau_empty]),
               "action": action}
    for load, tolerance in (("servo", 0.02), ("gravity", None)):
        progress = pour_progress(episode, ProgressConfig(load=load, window=3))
        error = np.abs(progress.held_mass[5:, 0] - 0.3)
        if tolerance is not None:
            assert np.max(error) < tolerance
            assert np.max(progress.held_mass[5:, 1]) < tolerance
        else:  # the gravity residual misreads the moving arm by far more
            assert np.mean(error) > 5 * 0.02 or np.mean(progress.measured[5:, 0]) < 0.5


def test_servo_replay_drives_the_targets_a_perturbed_demonstration_sent():
    n = 30
    q, tau, sent, _ = record_arm(arm_targets(n, amplitude=0.1), payload=0.3)
    state = np.hstack([q, q, np.ones((n, 2))])
    offset = np.zeros((n, 16))
    offset[:, :7] = 0.03 * np.sin(np.arange(n)[:, None] * 0.7 + np.arange(7))
    action = np.hstack([sent, sent, np.ones((n, 2))]) - offset
    episode = {"robot_state": state, "joint_torque": np.hstack([tau, tau]), "action": action,
               COMMAND_OFFSET: offset}
    cfg = ProgressConfig(load="servo", window=3)
    error = np.abs(pour_progress(episode, cfg).held_mass[5:, 0] - 0.3)
    assert np.max(error) < 0.02
    # Read as the targets, the expert's actions alone misweigh the disturbed arm.
    del episode[COMMAND_OFFSET]
    assert np.mean(np.abs(pour_progress(episode, cfg).held_mass[5:, 0] - 0.3)) > 0.05


def test_bad_settings_and_steps_are_refused():
    with pytest.raises(ValueError, match="unknown progress config keys"):
        ProgressConfig.from_mapping({"windows": 3})
    with pytest.raises(ValueError, match="'gravity' or 'servo'"):
        ProgressConfig(load="inverse")
    with pytest.raises(ValueError, match="mode"):
        ProgressConfig(mode="com")
    tracker = ProgressTracker(CFG)
    with pytest.raises(RuntimeError, match="before reset"):
        tracker.update(np.zeros(16), np.zeros(14), np.zeros(16))
    with pytest.raises(ValueError, match="robot_state"):
        tracker.reset(np.zeros(14), np.zeros(14))
    with pytest.raises(ValueError, match="action"):
        pour_progress({"robot_state": np.zeros((3, 16)), "joint_torque": np.zeros((3, 14))})


def test_load_torque_methods_of_an_episode():
    n = 12
    q, tau, targets, weight = record_arm(arm_targets(n, amplitude=0.1), payload=0.0)
    state = np.hstack([q, q, np.ones((n, 2))])
    action = np.hstack([targets, targets, np.ones((n, 2))])
    torque = np.hstack([tau, tau])
    gravity = load_torque(state, torque, "right", "gravity")
    np.testing.assert_allclose(
        gravity, tau - default_model().arms["right"].gravity_torque(q, np.ones(n)))
    servo = load_torque(state, torque, "left", "servo", action=action)
    np.testing.assert_array_equal(servo[0], servo[1])
    assert np.sqrt(np.mean(servo[2:] ** 2)) < 0.1 < np.sqrt(np.mean(gravity[2:] ** 2))
    inverse = load_torque(state, torque, "left", "inverse", timestamps=np.arange(n) * 0.1)
    # 10 Hz differences miss the servo's transient inside each period: about nothing removed
    inside = slice(2, -2)  # central differences
    assert np.sqrt(np.mean(inverse[inside] ** 2)) > 0.8 * np.sqrt(np.mean(gravity[inside] ** 2))
    with pytest.raises(ValueError, match="timestamps"):
        load_torque(state, torque, "left", "inverse")
    with pytest.raises(ValueError, match="action"):
        load_torque(state, torque, "left", "servo")
    with pytest.raises(ValueError, match="method"):
        load_torque(state, torque, "left", "wrench")


def test_the_config_follows_the_torque_recording_a_store_describes():
    store = SimpleNamespace(attrs={
        "source_container_mass": 0.2,
        TORQUE_RECORDING_KEY: {"control_hz": 20.0, "interpolate_targets": True,
                               "torque_lowpass_hz": None, "torque_noise_std": 0.0}})
    cfg = progress_config_for(store, {"window": 4, "interpolate_targets": False})
    assert (cfg.control_hz, cfg.interpolate_targets, cfg.lowpass_hz, cfg.window) == (
        20.0, True, None, 4)  # the store's recording wins over the config's
    assert (cfg.source_container_mass, cfg.target_container_mass) == (0.2, CONTAINER)
    assert cfg.recording == ServoRecording(20.0, True, None, cfg.iterations)
    assert not progress_config_for(store, interpolate_targets=False).interpolate_targets
    assert not progress_config_for(SimpleNamespace(attrs={})).interpolate_targets


def test_held_mass_errors_score_each_arm_where_it_holds():
    n = 10
    held = [np.r_[np.zeros(2), np.full(8, 0.4)], np.full(n, 0.2)]
    estimate = np.stack([held[0] * 1.1, held[1] * 0.8], axis=1)
    estimate[:2, 0] = 5.0  # the left holds nothing there: not scored
    estimate[3, 0] = np.nan  # no estimate: not scored
    pour = np.arange(n) >= 5
    still = [np.arange(n) < 5, np.ones(n, dtype=bool)]
    errors = held_mass_errors(estimate, held, pour, still, source_mass=CONTAINER)
    assert errors.pour == pytest.approx((0.1, 0.2))
    assert errors.still == pytest.approx((0.1, 0.2))
    # grains 0.28 kg, estimated 0.44 - 0.12
    assert errors.grain_pour == pytest.approx(0.04 / 0.28)
