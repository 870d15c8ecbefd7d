"""The dataset schema of a pouring store: its keys, their dimensions, column names, arm order.

A zarr replay buffer (README "Bring your own data") holds per step::

    camera_0 .. camera_2  uint8 (H, W, 3)  top view, left wrist, right wrist
    robot_state      float32 (16,)  left q1..q7, right q1..q7 [rad], left, right gripper [0..1]
    joint_torque     float32 (14,)  measured joint torque [Nm], left tau1..tau7, right tau1..tau7
    action           float32 (16,)  joint position targets + gripper commands, as robot_state
    ee_wrench        float32 (12,)  optional: per arm [Fx Fy Fz Tx Ty Tz]
    external_torque  float32 (14,)  optional: model-compensated joint torque
    timestamp        float64 ()     seconds

and the simulator adds ground truth that real data lacks: ``object_state`` (14,) (the source's
and the target's pose [x y z qw qx qy qz]), the expert's ``phase`` and the grain counts; a
store of perturbed demonstrations (``diffpour.sim.perturbation``) adds ``command_offset``
(16,), what the joint targets sent differed from the recorded action.

The simulator, the collector, the dataset, the offline evaluation, the force analysis and the
bag converter take the names and sizes from here. It imports nothing of diffpour: every layer
may use it.
"""

from collections.abc import Mapping
from typing import Any

import numpy as np

ARMS = ("left", "right")  # the order of every per-arm block: the left arm (it pours) first
JOINTS_PER_ARM = 7  # KUKA LBR iiwa 7: A1..A7
N_ARM_JOINTS = JOINTS_PER_ARM * len(ARMS)  # 14: robot_state's and action's leading columns
N_GRIPPERS = len(ARMS)
ROBOT_STATE_DIM = N_ARM_JOINTS + N_GRIPPERS  # 16
ACTION_DIM = ROBOT_STATE_DIM  # the same columns, as targets
WRENCH_DIM = 6  # per arm: [Fx Fy Fz Tx Ty Tz]
EE_WRENCH_DIM = WRENCH_DIM * len(ARMS)  # 12
CONTAINERS = ("source", "target")  # object_state's order: the filled one first
POSE_DIM = 7  # [x y z qw qx qy qz]
OBJECT_STATE_DIM = POSE_DIM * len(CONTAINERS)  # 14

# Keys.
CAMERAS = ("camera_0", "camera_1", "camera_2")  # top, left wrist, right wrist
ROBOT_STATE = "robot_state"
JOINT_TORQUE = "joint_torque"
ACTION = "action"
EE_WRENCH = "ee_wrench"
EXTERNAL_TORQUE = "external_torque"
TIMESTAMP = "timestamp"
OBJECT_STATE = "object_state"  # simulator only
# Simulator only, in perturbed demonstrations: the servo's target was action + command_offset.
COMMAND_OFFSET = "command_offset"
PHASE = "phase"  # simulator only: the scripted expert's phase id per step
GRAIN_KEYS = ("grains_source", "grains_target", "grains_spilled", "grains_flight")
SIM_STEP_KEYS = (PHASE, *GRAIN_KEYS)  # the simulator's int32 per-step keys

# Column names (offline evaluation, plots, exports), in the arrays' order.
JOINT_NAMES = tuple(f"{arm}_q{j}" for arm in ARMS for j in range(1, JOINTS_PER_ARM + 1))
GRIPPER_NAMES = tuple(f"{arm}_gripper" for arm in ARMS)
ROBOT_STATE_NAMES = JOINT_NAMES + GRIPPER_NAMES
ACTION_NAMES = ROBOT_STATE_NAMES
TORQUE_NAMES = tuple(f"{arm}_tau{j}" for arm in ARMS for j in range(1, JOINTS_PER_ARM + 1))

GRIPPERS = slice(N_ARM_JOINTS, N_ARM_JOINTS + N_GRIPPERS)  # robot_state's and action's


def commands_sent(episode: Mapping[str, Any]) -> Any:
    """The joint targets the servo received: ``action``, plus ``command_offset`` where a
    perturbed demonstration stored one (None without ``action``)."""
    action = episode.get(ACTION)
    offset = episode.get(COMMAND_OFFSET)
    if action is None or offset is None:
        return action
    return np.asarray(action, dtype=np.float64) + np.asarray(offset, dtype=np.float64)


def arm_index(arm: str) -> int:
    """0 for the left arm, 1 for the right arm."""
    if arm not in ARMS:
        raise ValueError(f"arm must be one of {ARMS}, found {arm!r}")
    return ARMS.index(arm)


def arm_joint_slice(arm: str) -> slice:
    """Slice of the arm's seven joints in robot_state / joint_torque / action."""
    start = arm_index(arm) * JOINTS_PER_ARM
    return slice(start, start + JOINTS_PER_ARM)


def joint_column(arm: str, joint: int) -> int:
    """Column of joint ``joint`` (1-based, 1..7, as the thesis counts) of ``arm``."""
    if not 1 <= int(joint) <= JOINTS_PER_ARM:
        raise ValueError(f"joint must be in 1..{JOINTS_PER_ARM} (1-based), found {joint!r}")
    return arm_index(arm) * JOINTS_PER_ARM + int(joint) - 1


def gripper_column(arm: str) -> int:
    """Column of the arm's gripper command in robot_state / action (14 left, 15 right)."""
    return N_ARM_JOINTS + arm_index(arm)


def wrench_slice(arm: str) -> slice:
    """Slice of the arm's [Fx Fy Fz Tx Ty Tz] in ee_wrench."""
    start = arm_index(arm) * WRENCH_DIM
    return slice(start, start + WRENCH_DIM)


def wrench_force_slice(arm: str) -> slice:
    """Slice of the arm's force [Fx Fy Fz] in ee_wrench."""
    start = wrench_slice(arm).start
    return slice(start, start + 3)
