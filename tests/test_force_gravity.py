"""Gravity model, residual torque and payload estimate against the MuJoCo iiwa 7 simulated
with its own position servos (qfrc_actuator is the motor torque, as the simulator records)."""

import mujoco
import numpy as np
import pytest

from diffpour.force.gravity import (
    ARM_XML,
    ArmModel,
    DualArmModel,
    Payload,
    default_model,
    residual_torque,
)
from diffpour.force.payload import estimate_held_mass, estimate_payload
from diffpour.force.tool import Tool

POSES = np.array([
    [0.3, 0.6, -0.2, -1.2, 0.4, 0.9, 0.1],
    [-0.5, 0.9, 0.3, -0.8, -0.6, 1.2, -1.0],
    [0.9, 0.3, 0.6, -1.6, 0.2, -0.7, 2.0],
    [0.0, 1.1, 0.0, -0.4, 1.0, 0.5, 0.0],
])


def arm_spec(tool=None):
    """The simulated arm; ``tool``: a Tool mounted in place of its gripper (mass 0: none)."""
    spec = mujoco.MjSpec.from_file(str(ARM_XML))
    if tool is not None:
        spec.delete(spec.body("gripper"))
        if tool.mass > 0:
            inertia = tool.inertia if len(tool.inertia) == 6 else (*tool.inertia, 0, 0, 0)
            spec.body("link_7").add_body(
                name="tool", pos=(np.asarray(spec.site("flange").pos) + tool.com).tolist(),
                mass=tool.mass, ipos=[0, 0, 0], fullinertia=list(inertia), explicitinertial=True)
    return spec


def hold_still(poses, load_mass=0.0, load_offset=(0.0, 0.0, 0.155), weld=False, steps=600,
               tool=None):
    """Servo the arm (with ``tool`` for its gripper, see arm_spec) at each pose, with an
    optional load at the flange, until it settles; returns the settled joint positions and the
    actuator torques (7 each)."""
    spec = arm_spec(tool)
    flange = np.asarray(spec.site("flange").pos) + np.asarray(load_offset)
    if load_mass > 0 and not weld:
        spec.body("link_7").add_body(name="load", pos=flange.tolist(), mass=load_mass,
                                     ipos=[0, 0, 0], inertia=[2e-4] * 3, explicitinertial=True)
    if load_mass > 0 and weld:
        # a free body welded to the flange, like a grasped object
        load = spec.worldbody.add_body(name="load", pos=[0.0, 0.0, 1.5])
        load.add_freejoint()
        load.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.03, 0, 0], mass=load_mass,
                      contype=0, conaffinity=0)
        # weld data: anchor (3), pose of the load in link_7's frame (3 + 4), torque scale
        spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name1="link_7", name2="load",
                          objtype=mujoco.mjtObj.mjOBJ_BODY, solref=[0.01, 1.0],
                          data=[0, 0, 0, *flange, 1, 0, 0, 0, 1, 0])
    model = spec.compile()
    data = mujoco.MjData(model)
    qs, taus = [], []
    for pose in poses:
        mujoco.mj_resetData(model, data)
        data.qpos[:7] = pose
        data.ctrl[:7] = pose
        if weld:
            mujoco.mj_forward(model, data)
            site = model.site("flange").id
            rot = data.site_xmat[site].reshape(3, 3)
            adr = model.jnt_qposadr[model.body("load").jntadr[0]]
            data.qpos[adr:adr + 3] = data.site_xpos[site] + rot @ np.asarray(load_offset)
            mujoco.mju_mat2Quat(data.qpos[adr + 3:adr + 7], rot.reshape(-1))
        for _ in range(steps):
            mujoco.mj_step(model, data)
        assert np.abs(data.qvel[:7]).max() < 1e-3  # settled
        qs.append(data.qpos[:7].copy())
        taus.append(data.qfrc_actuator[:7].copy())
    return np.array(qs), np.array(taus)


def test_arm_held_still_without_payload_has_near_zero_residual():
    q, tau = hold_still(POSES)
    arm = ArmModel()
    tau_grav = arm.gravity_torque(q)
    assert np.abs(tau).max() > 10.0  # gravity dominates the raw torque
    residual = tau - tau_grav
    assert np.abs(residual).max() < 0.05
    # the dual-arm entry point: both arms, robot_state order, float32 in -> float32 out
    state = np.zeros((len(q), 16), dtype=np.float32)
    state[:, 0:7] = q
    state[:, 7:14] = q[::-1]
    torque = np.concatenate([tau, tau[::-1]], axis=1).astype(np.float32)
    res14 = residual_torque(state, torque)
    assert res14.shape == (len(q), 14) and res14.dtype == np.float32
    assert np.abs(res14).max() < 0.05
    assert np.allclose(residual_torque(state[:, :14], torque), res14, atol=1e-5)


@pytest.mark.parametrize("weld", [False, True], ids=["rigid_body", "welded_free_body"])
def test_held_mass_shows_in_the_residual_and_is_estimated(weld):
    mass = 0.6
    q, tau = hold_still(POSES, load_mass=mass, weld=weld)
    arm = ArmModel()
    residual = tau - arm.gravity_torque(q)
    assert np.abs(residual).max() > 1.0  # the load is visible
    # the gravity model with the same payload explains the torque
    loaded = ArmModel(payload=Payload(mass, (0.0, 0.0, 0.155)))
    assert np.abs(tau - loaded.gravity_torque(q)).max() < 0.05
    estimate = estimate_payload(residual, q, arm, mode="point")
    np.testing.assert_allclose(estimate.mass, mass, rtol=0.01)


def test_free_com_mode_recovers_an_off_centre_mass():
    mass, offset = 0.8, (0.03, -0.02, 0.19)
    q, tau = hold_still(POSES, load_mass=mass, load_offset=offset)
    arm = ArmModel()
    residual = tau - arm.gravity_torque(q)
    point = estimate_payload(residual, q, arm, mode="point").mass
    free = estimate_payload(residual, q, arm, mode="free_com").mass
    assert np.abs(free - mass).max() < 0.01 * mass
    assert np.abs(free - mass).max() < np.abs(point - mass).max()


def test_dual_arm_payload_and_held_mass_entry_point():
    q, tau = hold_still(POSES[:2], load_mass=0.4)
    state = np.zeros((2, 16))
    state[:, 0:7] = q
    state[:, 7:14] = POSES[2:4]
    torque = np.zeros((2, 14))
    torque[:, 0:7] = tau
    torque[:, 7:14] = default_model().arms["right"].gravity_torque(POSES[2:4])
    left = estimate_held_mass(state, torque, arm="left")
    right = estimate_held_mass(state, torque, arm="right")
    np.testing.assert_allclose(left.mass, 0.4, rtol=0.01)
    assert np.abs(right.mass).max() < 0.01
    model = DualArmModel(payloads={"left": Payload(0.4, (0.0, 0.0, 0.155))})
    assert np.abs(residual_torque(state, torque, model)).max() < 0.05


LAB_TOOL = Tool(mass=1.7, com=(0.01, -0.02, 0.09), inertia=(0.004, 0.005, 0.003),
                tcp=(0.0, 0.0, 0.2))


def test_a_lab_tool_or_a_bare_flange_replaces_the_simulator_gripper():
    q, tau = hold_still(POSES, tool=LAB_TOOL)
    assert np.abs(tau - ArmModel(tool=LAB_TOOL).gravity_torque(q)).max() < 0.05
    assert np.abs(tau - ArmModel().gravity_torque(q)).max() > 0.5  # the wrong tool shows
    q, tau = hold_still(POSES, tool=Tool(mass=0.0))
    bare = ArmModel(tool=None)
    assert np.abs(tau - bare.gravity_torque(q)).max() < 0.05
    assert np.abs(tau - ArmModel().gravity_torque(q)).max() > 0.5
    np.testing.assert_array_equal(bare.tcp_offset, 0.0)  # no TCP: a held mass is at the flange
    # the dual-arm model carries each arm's own tool
    model = DualArmModel(tools={"left": LAB_TOOL, "right": None})
    state = np.concatenate([POSES[:2], POSES[2:4], np.zeros((2, 2))], axis=1)
    np.testing.assert_allclose(model.gravity_torque(state)[:, :7],
                               ArmModel(tool=LAB_TOOL).gravity_torque(POSES[:2]), atol=1e-12)
    np.testing.assert_allclose(model.gravity_torque(state)[:, 7:],
                               bare.gravity_torque(POSES[2:4]), atol=1e-12)


def test_held_mass_is_estimated_at_the_tools_tcp():
    mass = 0.5
    q, tau = hold_still(POSES, load_mass=mass, load_offset=LAB_TOOL.tcp, tool=LAB_TOOL)
    arm = ArmModel(tool=LAB_TOOL)
    np.testing.assert_allclose(arm.tcp_offset, LAB_TOOL.tcp, atol=1e-12)
    estimate = estimate_payload(tau - arm.gravity_torque(q), q, arm, mode="point")
    np.testing.assert_allclose(estimate.mass, mass, rtol=0.01)
    # the simulator's gripper in the model instead: its lighter weight reads as held mass
    wrong = ArmModel()
    assert np.abs(estimate_payload(tau - wrong.gravity_torque(q), q, wrong).mass - mass).min() > 0.1


SPINNING_TOOL = Tool(mass=2.5, com=(0.03, 0.0, 0.12),
                     inertia=(0.06, 0.08, 0.05, 0.01, -0.008, 0.005))


@pytest.mark.parametrize("tool", [None, SPINNING_TOOL], ids=["sim_gripper", "lab_tool"])
def test_inverse_dynamics_matches_a_moving_simulated_arm(tool):
    model = arm_spec(tool).compile()
    # explicit servo damping: the default implicit integrator folds the servo's velocity gain
    # into the mass matrix, so the recorded torque would not be M qdd + bias exactly
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    data = mujoco.MjData(model)
    data.qpos[:7] = POSES[0]
    dt = model.opt.timestep
    qs, taus = [], []
    for k in range(400):
        data.ctrl[:7] = POSES[0] + 0.3 * (1 - np.cos(2 * np.pi * 0.5 * k * dt))
        qs.append(data.qpos[:7].copy())  # the state the step's torque belongs to
        mujoco.mj_step(model, data)
        taus.append(data.qfrc_actuator[:7].copy())
    q, tau = np.array(qs), np.array(taus)
    state = np.zeros((len(q), 14))
    state[:, :7], state[:, 7:] = q, POSES[1]
    t = np.arange(len(q)) * dt
    arms = default_model() if tool is None else DualArmModel(tools={"left": tool})
    full = arms.inverse_dynamics(state, t)[:, :7]
    grav = arms.gravity_torque(state)[:, :7]
    inner = slice(5, -5)  # finite differences are one-sided at the ends
    assert np.abs(tau - grav)[inner].max() > 5.0  # the motion is far from quasi-static
    # what is left is the joints' friction loss (0.1 Nm in the model)
    assert np.abs(tau - full)[inner].max() < 0.2
    torque = np.concatenate([tau, np.zeros_like(tau)], axis=1)
    residual = residual_torque(state, torque, arms, dynamics="inverse", timestamps=t)
    np.testing.assert_allclose(residual[:, :7], tau - full, atol=1e-9)
    if tool is not None:  # its inertia matters: a point mass of the same weight misses it
        point = DualArmModel(tools={"left": Tool(tool.mass, tool.com)})
        missed = np.abs(tau - point.inverse_dynamics(state, t)[:, :7])[inner].max()
        assert missed > 3 * np.abs(tau - full)[inner].max(), missed


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"joint_torque must be \(T, 14\)"):
        residual_torque(np.zeros((3, 16)), np.zeros((3, 7)))
    with pytest.raises(ValueError, match=r"robot_state must be \(T, 16\) with T = 3"):
        residual_torque(np.zeros((4, 16)), np.zeros((3, 14)))
    with pytest.raises(ValueError, match=r"robot_state must be \(T, 16\)"):
        default_model().gravity_torque(np.zeros((3, 12)))
    with pytest.raises(ValueError, match="NaN or Inf"):
        residual_torque(np.full((2, 16), np.nan), np.zeros((2, 14)))
    with pytest.raises(ValueError, match="needs the episode's timestamps"):
        residual_torque(np.zeros((4, 16)), np.zeros((4, 14)), dynamics="inverse")
    with pytest.raises(ValueError, match="payload mass"):
        Payload(-1.0)

