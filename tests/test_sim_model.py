"""The MJCF assets: the single-arm iiwa 7 model and the dual-arm scene compile and match the
published robot."""

import math

import mujoco
import numpy as np
import pytest

import diffpour.sim  # noqa: F401  (selects headless rendering before mujoco loads)
from diffpour.sim.scene import ARM_XML, SceneConfig, build_model

LINK_MASSES = [4.855658, 3.394011, 4.031991, 3.394011, 4.031989, 1.529239, 2.403626, 0.259474]


@pytest.fixture(scope="module")
def arm():
    return mujoco.MjModel.from_xml_path(str(ARM_XML))


def test_arm_masses_match_published_model(arm):
    masses = [arm.body(f"link_{i}").mass[0] for i in range(8)]
    np.testing.assert_allclose(masses, LINK_MASSES, rtol=1e-5)
    assert sum(masses) == pytest.approx(23.9, abs=0.01)
    gripper = sum(arm.body(n).mass[0] for n in ("gripper", "finger_left", "finger_right"))
    assert gripper == pytest.approx(1.0, abs=0.05)


def test_arm_kinematics_and_limits(arm):
    data = mujoco.MjData(arm)
    mujoco.mj_forward(arm, data)
    # Straight up: base 0.34 + 0.40 + 0.40 + flange 0.126 above the base plate.
    assert data.site("flange").xpos[2] == pytest.approx(0.34 + 0.40 + 0.40 + 0.126, abs=1e-6)
    a2 = data.xpos[arm.body("link_2").id][2]
    a4 = data.xpos[arm.body("link_4").id][2]
    a6 = data.xpos[arm.body("link_6").id][2]
    assert (a2, a4 - a2, a6 - a4) == pytest.approx((0.34, 0.40, 0.40), abs=1e-6)
    limits = [170, 120, 170, 120, 170, 120, 175]
    for i, deg in enumerate(limits, start=1):
        lo, hi = arm.joint(f"A{i}").range
        assert (lo, hi) == pytest.approx((-math.radians(deg), math.radians(deg)), abs=1e-5)


def test_gripper_stroke_is_50mm(arm):
    assert arm.joint("finger_left").range[1] * 2 == pytest.approx(0.05)


def test_arm_servo_holds_a_pose_against_gravity(arm):
    data = mujoco.MjData(arm)
    q = np.array([0.3, 0.6, -0.2, -1.2, 0.4, 0.8, 0.1])
    data.qpos[:7] = q
    data.ctrl[:7] = q
    for _ in range(500):
        mujoco.mj_step(arm, data)
    assert np.max(np.abs(data.qpos[:7] - q)) < 2e-3
    # The actuators carry the arm's weight: the applied torque is the gravity torque.
    probe = mujoco.MjData(arm)
    probe.qpos[:] = data.qpos
    mujoco.mj_forward(arm, probe)
    np.testing.assert_allclose(data.qfrc_actuator[:7], probe.qfrc_bias[:7], atol=0.3)
    assert abs(data.qfrc_actuator[1]) > 10.0


def test_scene_compiles_with_two_arms_cameras_and_grains():
    cfg = SceneConfig(n_grains_max=20)
    model = build_model(cfg)
    names = [model.actuator(i).name for i in range(model.nu)]
    assert len(names) == 16
    assert names[:8] == [f"left/A{i}" for i in range(1, 8)] + ["left/gripper"]
    for cam in ("camera_0", "camera_1", "camera_2"):
        assert model.camera(cam).id >= 0
    assert sum(model.body(f"grain{i}").mass[0] for i in range(20)) > 0
    assert model.opt.solver == mujoco.mjtSolver.mjSOL_CG
    assert model.opt.timestep == pytest.approx(0.004)
    assert model.vis.quality.shadowsize == 0 and model.vis.quality.offsamples == 0
