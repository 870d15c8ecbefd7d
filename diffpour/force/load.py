"""The load torque of one arm: what its joints carry beyond the arm's own dynamics.

Three estimates from a recorded episode (robot_state (T, 16), joint_torque (T, 14)):

- ``gravity``: tau - g(q), exact for a load held still;
- ``inverse``: tau minus the model's inverse dynamics with joint speed and acceleration
  differenced from q at the recording rate (10 Hz). Those differences average over a control
  period and miss the servo's transient inside it, so on a recording with held targets
  (the simulator's default) this removes about nothing (``tests/test_force_progress.py``);
- ``servo``: the control periods replayed with the servo and the arm's dynamics
  (:mod:`diffpour.force.servo`); needs the joint targets sent (``action``).
"""

from __future__ import annotations

import numpy as np

from diffpour.common.schema import (
    N_ARM_JOINTS,
    ROBOT_STATE_DIM,
    arm_joint_slice,
    gripper_column,
)
from diffpour.force.gravity import DualArmModel, default_model, residual_torque
from diffpour.force.servo import ServoRecording, ServoReplay

LOAD_METHODS = ("gravity", "inverse", "servo")


def check_load_method(method: str) -> str:
    if method not in LOAD_METHODS:
        raise ValueError(f"load torque method must be one of {LOAD_METHODS}, found {method!r}")
    return method


def load_torque(robot_state: np.ndarray, joint_torque: np.ndarray, arm: str,
                method: str = "servo", timestamps: np.ndarray | None = None,
                action: np.ndarray | None = None, model: DualArmModel | None = None,
                recording: ServoRecording | None = None) -> np.ndarray:
    """The arm's load torque (T, 7) [Nm] over one episode. ``inverse`` needs ``timestamps``
    (T,), ``servo`` the ``action`` (T, 16 or 14) that followed each step and the recording's
    servo settings (default: the simulator's defaults); ``servo`` copies its second step into
    the first, which ends no control period."""
    check_load_method(method)
    model = model or default_model()
    if method in ("gravity", "inverse"):
        # the dataset's residual torque (diffpour.force.gravity), of this arm
        # float64 in, so a float32 recording is not rounded back to float32
        return residual_torque(robot_state, np.asarray(joint_torque, dtype=np.float64), model,
                               method, timestamps)[:, arm_joint_slice(arm)]
    state = np.asarray(robot_state, dtype=np.float64)
    torque = np.asarray(joint_torque, dtype=np.float64)
    if state.ndim != 2 or state.shape[1] != ROBOT_STATE_DIM or torque.shape != (
            len(state), N_ARM_JOINTS):
        raise ValueError(f"robot_state must be (T, {ROBOT_STATE_DIM}) and joint_torque "
                         f"(T, {N_ARM_JOINTS}), found {state.shape} and {torque.shape}")
    joints = arm_joint_slice(arm)
    if action is None:
        raise ValueError("load torque 'servo' needs the joint targets sent (the episode's "
                         "'action')")
    action = np.asarray(action, dtype=np.float64)
    if action.ndim != 2 or len(action) != len(state) or action.shape[1] < N_ARM_JOINTS:
        raise ValueError(f"action must be (T, >= {N_ARM_JOINTS}) with T = {len(state)}, found "
                         f"{action.shape}")
    if len(state) < 2:
        raise ValueError("load torque 'servo' needs at least 2 steps (one control period)")
    replay = ServoReplay(model.arms[arm], recording)
    out = replay.estimate(state[:, joints], torque[:, joints], action[:, joints],
                          state[:, gripper_column(arm)])
    out[0] = out[1]
    return out
