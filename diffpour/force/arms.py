"""Column layout of the dual-arm arrays (robot_state, joint_torque, ee_wrench).

The dataset stores the LEFT arm first: robot_state = left q1..q7, right q1..q7, left gripper,
right gripper; joint_torque = left tau1..tau7, right tau1..tau7; ee_wrench = left
[Fx Fy Fz Tx Ty Tz], right [Fx Fy Fz Tx Ty Tz].
"""

ARMS = ("left", "right")
N_ARM_JOINTS = 7


def arm_index(arm: str) -> int:
    """0 for the left arm, 1 for the right arm."""
    if arm not in ARMS:
        raise ValueError(f"arm must be one of {ARMS}, found {arm!r}")
    return ARMS.index(arm)


def arm_joint_slice(arm: str) -> slice:
    """Slice of the arm's seven joints in robot_state / joint_torque."""
    start = arm_index(arm) * N_ARM_JOINTS
    return slice(start, start + N_ARM_JOINTS)


def joint_column(arm: str, joint: int) -> int:
    """Column of joint ``joint`` (1-based, 1..7, as the thesis counts) of ``arm``."""
    if not 1 <= int(joint) <= N_ARM_JOINTS:
        raise ValueError(f"joint must be in 1..{N_ARM_JOINTS} (1-based), found {joint!r}")
    return arm_index(arm) * N_ARM_JOINTS + int(joint) - 1


def gripper_column(arm: str) -> int:
    """Column of the arm's gripper command in robot_state (14 left, 15 right)."""
    return 2 * N_ARM_JOINTS + arm_index(arm)


def wrench_force_slice(arm: str) -> slice:
    """Slice of the arm's force [Fx Fy Fz] in ee_wrench (T, 12)."""
    start = arm_index(arm) * 6
    return slice(start, start + 3)
