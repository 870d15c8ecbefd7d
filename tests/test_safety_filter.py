"""The action safety filter: limits from the iiwa 7 model, clamp and stop, counts, config."""

from pathlib import Path

import mujoco
import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from diffpour.safety.action_safety import (
    CHECKS,
    ActionSafetyConfig,
    ActionSafetyFilter,
    TcpBox,
    combine_reports,
)
from diffpour.sim.pouring_env import JOINT_SPEED_LIMITS
from diffpour.sim.scene import ARM_XML

REPO = Path(__file__).resolve().parents[1]
# A pose inside every joint range, grippers half closed.
HOME = np.array([0.3, 0.5, -0.2, -1.5, 0.1, 0.6, 0.2, -0.3, 0.5, 0.2, -1.5, -0.1, 0.6, -0.2,
                 0.5, 0.5])


def fresh(**settings) -> ActionSafetyFilter:
    f = ActionSafetyFilter(settings)
    f.reset(HOME)
    return f


def test_limits_come_from_the_arm_model_and_the_data_sheet_speeds():
    arm = mujoco.MjModel.from_xml_path(str(ARM_XML))  # one arm, read on its own
    ranges = arm.jnt_range[[arm.joint(f"A{i}").id for i in range(1, 8)]]
    f = ActionSafetyFilter({"joint_margin_rad": 0.05, "max_joint_speed_fraction": 0.5,
                            "control_hz": 20.0})
    np.testing.assert_allclose(f.lower, np.tile(ranges[:, 0], 2) + 0.05)
    np.testing.assert_allclose(f.upper, np.tile(ranges[:, 1], 2) - 0.05)
    np.testing.assert_allclose(f.max_joint_step, np.tile(JOINT_SPEED_LIMITS, 2) * 0.5 / 20.0)
    assert f.max_gripper_step == pytest.approx(2.0 / 20.0)


def test_targets_within_the_limits_pass_unchanged():
    f = fresh()
    rng = np.random.default_rng(0)
    chunk = HOME + np.concatenate([rng.uniform(-1, 1, (6, 14)) * f.max_joint_step * 0.9,
                                   np.zeros((6, 2))], axis=1).cumsum(axis=0) * 0.15
    chunk = chunk.astype(np.float32)
    out = f.filter_chunk(chunk)
    np.testing.assert_array_equal(out, chunk)  # the very same values
    assert f.report() == {"enabled": True, "mode": "clamp", "steps": 6, "intervened_steps": 0,
                          "held_steps": 0, "interventions": dict.fromkeys(CHECKS, 0)}


def test_clamp_keeps_joints_inside_the_limits_with_the_margin():
    f = fresh(max_joint_speed_fraction=1.0, control_hz=0.1)  # steps of up to ~17 rad: no limit
    target = HOME.copy()
    target[0], target[8] = 10.0, -10.0
    out = f.step(target)
    assert out.reasons == ("joint_limit",) and not out.stopped
    assert out.target[0] == pytest.approx(f.upper[0]) and out.target[8] == f.lower[8]
    np.testing.assert_array_equal(np.delete(out.target, [0, 8]), np.delete(target, [0, 8]))
    assert f.report()["interventions"]["joint_limit"] == 1


def test_clamp_shortens_an_arms_step_as_a_whole_and_limits_the_gripper_rate():
    f = fresh()
    target = HOME.copy()
    target[:7] += np.array([1.0, 0.5, 0, 0, 0, 0, -0.25])  # the left arm jumps
    target[14] = 1.0  # the left gripper snaps shut
    out = f.step(target)
    assert set(out.reasons) == {"joint_step", "gripper_rate"}
    step = out.target[:7] - HOME[:7]
    ratio = np.abs(step) / f.max_joint_step[:7]
    assert ratio.max() == pytest.approx(1.0)  # the fastest joint at its limit
    np.testing.assert_allclose(step / step[0], np.array([1.0, 0.5, 0, 0, 0, 0, -0.25]))
    np.testing.assert_array_equal(out.target[7:14], HOME[7:14])  # the right arm is untouched
    assert out.target[14] == pytest.approx(HOME[14] + f.max_gripper_step)
    # The next period continues from the clamped target, not from the asked one.
    again = f.step(target)
    np.testing.assert_allclose(again.target[:7] - out.target[:7], step)
    assert f.report()["intervened_steps"] == 2
    assert f.report()["interventions"]["joint_step"] == 2


@pytest.mark.parametrize("settings", [{}, {"mode": "stop"}, {"enabled": False}])
def test_nan_or_inf_always_holds_the_last_safe_target(settings):
    f = fresh(**settings)
    ok = HOME.copy()
    ok[0] += 0.01
    f.step(ok)
    chunk = np.stack([HOME, HOME, HOME])
    chunk[0, 3] = np.nan
    chunk[1, 0] = np.inf
    out = f.filter_chunk(chunk)
    np.testing.assert_array_equal(out, np.stack([ok] * 3))  # held, for the rest of the chunk
    report = f.report()
    assert report["interventions"]["non_finite"] == 1 and report["held_steps"] == 3
    assert report["steps"] == 4


def test_stop_mode_holds_for_the_rest_of_the_chunk():
    f = fresh(mode="stop")
    chunk = np.stack([HOME] * 4)
    chunk[1, 2] += 0.5  # too far in one period
    out = f.filter_chunk(chunk)
    np.testing.assert_array_equal(out, np.stack([HOME] * 4))
    report = f.report()
    assert report["interventions"]["joint_step"] == 1
    assert (report["steps"], report["intervened_steps"], report["held_steps"]) == (4, 1, 3)


def test_disabled_filter_passes_any_finite_target():
    f = fresh(enabled=False)
    target = HOME + 5.0
    np.testing.assert_array_equal(f.step(target).target, target)
    assert f.report()["intervened_steps"] == 0


def test_workspace_box_stops_the_tcp_at_its_boundary():
    box = TcpBox("right", [-1, -1, -1], [1, 1, 1])
    tcp = box.tcp(HOME[7:14])
    # A box whose top is 1 cm above the right TCP; the left arm has none.
    workspace = {"right": {"min": list(tcp - 0.5), "max": list(tcp + [0.5, 0.5, 0.01])}}
    f = fresh(workspace=workspace, max_joint_speed_fraction=1.0)
    target = HOME.copy()
    target[8] -= 0.1  # A2 back: the TCP rises
    target[:7] += 0.05  # the left arm may go anywhere
    assert box.tcp(target[7:14])[2] > tcp[2] + 0.01
    out = f.step(target)
    assert out.reasons == ("workspace",)
    top = box.tcp(out.target[7:14])[2]
    assert tcp[2] + 0.01 - 1e-5 < top <= tcp[2] + 0.01  # on the boundary, not short of it
    np.testing.assert_array_equal(out.target[:7], target[:7])
    # In stop mode the same step holds everything.
    stop = fresh(workspace=workspace, mode="stop", max_joint_speed_fraction=1.0)
    held = stop.step(target)
    assert held.stopped and held.reasons == ("workspace",)
    np.testing.assert_array_equal(held.target, HOME)


def test_filter_needs_the_robot_state_first_and_checks_shapes():
    f = ActionSafetyFilter()
    with pytest.raises(RuntimeError, match=r"call reset\(robot_state\)"):
        f.step(HOME)
    with pytest.raises(ValueError, match=r"robot_state must be 16 finite values, found shape"):
        f.reset(HOME[:14])
    f.reset(HOME)
    with pytest.raises(ValueError, match=r"action must have shape \(16,\), found \(14,\)"):
        f.step(HOME[:14])


@pytest.mark.parametrize(("settings", "match"), [
    ({"mode": "brake"}, r"mode must be one of \('clamp', 'stop'\), found 'brake'"),
    ({"max_joint_speed_fraction": 1.5}, r"max_joint_speed_fraction .* \(0, 1\], found 1.5"),
    ({"max_gripper_rate": 0}, "max_gripper_rate must be > 0, found 0"),
    ({"control_hz": -1}, "control_hz must be > 0"),
    ({"joint_margin_rad": -0.1}, r"joint_margin_rad must be in \[0, 0.5\)"),
    ({"workspace": {"middle": {"min": [0, 0, 0], "max": [1, 1, 1]}}},
     r"workspace arm must be one of \('left', 'right'\), found 'middle'"),
    ({"workspace": {"left": {"min": [0, 0, 1], "max": [1, 1, 1]}}}, "with min < max"),
    ({"workspace": {"left": {"max": [1, 1, 1]}}}, "must have exactly 'min' and 'max'"),
    ({"speed": 1.0}, r"unknown key\(s\) \['speed'\]"),
])
def test_bad_settings_are_refused_by_name(settings, match):
    with pytest.raises(ValueError, match=match):
        ActionSafetyFilter(settings)


def test_combined_reports_add_up():
    a, b = fresh(), fresh(mode="clamp")
    a.step(HOME + 1.0)
    b.step(HOME)
    b.step(np.full(16, np.nan))
    total = combine_reports([a.report(), b.report()])
    assert (total["steps"], total["intervened_steps"], total["held_steps"]) == (3, 2, 1)
    assert total["interventions"]["non_finite"] == 1
    assert total["interventions"]["joint_step"] == 1


def test_conf_node_is_the_filters_defaults_and_the_rollouts_take_it_switched_off():
    node = OmegaConf.load(REPO / "conf" / "safety" / "iiwa7.yaml")
    assert ActionSafetyConfig.from_config(node) == ActionSafetyConfig()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("train_diffusion_unet_hybrid",
                      overrides=["task=sim_pouring", "task.eval_runner.safety.mode=stop"])
    for runner, mode in (("env_runner", "clamp"), ("eval_runner", "stop")):
        safety = ActionSafetyConfig.from_config(cfg.task[runner].safety)
        assert safety.enabled is False and safety.mode == mode
        assert safety.max_joint_speed_fraction == ActionSafetyConfig().max_joint_speed_fraction
