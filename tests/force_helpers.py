"""A fast stand-in for the simulator's torque recording: one iiwa 7 of iiwa7.xml (friction,
servo and torque limits as in the workcell) with an optional point mass at its TCP, stepped
at the workcell's 4 ms and recorded at 10 Hz through the same 20 Hz low-pass."""

import math

import mujoco
import numpy as np

from diffpour.force.gravity import ARM_XML, ArmModel

SUBSTEPS = 25  # 10 Hz control on the 4 ms physics step
LOWPASS_HZ = 20.0


def arm_targets(n_steps: int, amplitude: float = 0.25, period_s: float = 4.0) -> np.ndarray:
    """Joint targets (n_steps, 7): a slow sweep of every joint around a bent pose."""
    base = np.array([0.3, 0.6, -0.2, -1.4, 0.2, 0.8, 0.1])
    phase = np.arange(n_steps)[:, None] * 0.1 * 2 * math.pi / period_s
    return base + amplitude * np.sin(phase + np.arange(7)[None, :])


def record_arm(targets: np.ndarray, payload: float = 0.0, interpolate: bool = False,
               gripper: float = 1.0):
    """(q, recorded torque, targets) at 10 Hz, and the payload's joint torque m g J^T z at
    each recorded step (the load a perfect estimate returns)."""
    spec = mujoco.MjSpec.from_file(str(ARM_XML))
    tcp_offset = ArmModel().tcp_offset
    if payload > 0:
        flange = np.asarray(spec.site("flange").pos)
        spec.body("link_7").add_body(name="payload", pos=(flange + tcp_offset).tolist(),
                                     mass=payload, ipos=[0.0, 0.0, 0.0],
                                     inertia=[1e-6, 1e-6, 1e-6], explicitinertial=True)
    model = spec.compile()
    data = mujoco.MjData(model)
    arm = [model.actuator(f"A{k}").id for k in range(1, 8)]
    dofs = [model.jnt_dofadr[model.joint(f"A{k}").id] for k in range(1, 8)]
    data.qpos[dofs] = targets[0]
    data.ctrl[arm] = targets[0]
    data.ctrl[model.actuator("gripper").id] = gripper * model.joint("finger_left").range[1]
    mujoco.mj_forward(model, data)
    alpha = model.opt.timestep / (model.opt.timestep + 1 / (2 * math.pi * LOWPASS_HZ))
    torque = data.qfrc_actuator[dofs].copy()
    for _ in range(100):  # settle at the first target
        mujoco.mj_step(model, data)
        torque += alpha * (data.qfrc_actuator[dofs] - torque)
    q_rec, tau_rec = [], []
    previous = targets[0]
    for t in range(len(targets)):
        q_rec.append(data.qpos[dofs].copy())
        tau_rec.append(torque.copy())
        for i in range(1, SUBSTEPS + 1):
            ramp = i / SUBSTEPS if interpolate else 1.0
            data.ctrl[arm] = previous + ramp * (targets[t] - previous)
            mujoco.mj_step(model, data)
            torque += alpha * (data.qfrc_actuator[dofs] - torque)
        previous = targets[t]
    q, tau = np.array(q_rec), np.array(tau_rec)
    arm_model = ArmModel()
    weight = np.array([payload * arm_model.gravity * arm_model.point_jacobians(qt)[0][2]
                       for qt in q])
    return q, tau, targets, weight
