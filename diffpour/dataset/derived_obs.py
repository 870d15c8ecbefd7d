"""Observation keys computed from the joint state instead of read from the store.

``ee_pose`` (18,) is each arm's TCP pose from forward kinematics of its measured joints, in
the arm's own base frame: left [x y z, first rotation column, second rotation column], then
right the same. A real robot's controller reports the same pose, so the key exists for real
data as much as for the simulator. The dataset, the simulated rollouts and any other caller
compute it with :func:`derived_observation`, so a policy sees the same values in training
and at run time; no store has to be rewritten to offer it.

Two columns of the rotation matrix (the "6-D" representation) describe the orientation
without the sign flips and wrap-arounds of quaternions or Euler angles, which a normalizer
and a network would otherwise see as jumps while the source is tilted to pour.
"""

from __future__ import annotations

import numpy as np

from diffpour.common.schema import ARMS, N_ARM_JOINTS, ROBOT_STATE_DIM, arm_joint_slice
from diffpour.force.gravity import default_model

DERIVED_SHAPES: dict[str, tuple[int, ...]] = {"ee_pose": (9 * len(ARMS),)}


def is_derived(key: str) -> bool:
    return key in DERIVED_SHAPES


def tcp_pose_features(robot_state: np.ndarray) -> np.ndarray:
    """(T, 18) TCP poses for robot_state (T, 16) or (T, 14); one step (16,) gives (18,)."""
    state = np.asarray(robot_state, dtype=np.float64)
    single = state.ndim == 1
    state = np.atleast_2d(state)
    if state.shape[1] not in (N_ARM_JOINTS, ROBOT_STATE_DIM):
        raise ValueError(f"ee_pose is derived from robot_state (T, {ROBOT_STATE_DIM}) or joint "
                         f"positions (T, {N_ARM_JOINTS}), found shape {np.shape(robot_state)}")
    out = np.empty((len(state), DERIVED_SHAPES["ee_pose"][0]), dtype=np.float32)
    for k, arm in enumerate(ARMS):
        arm_model = default_model().arms[arm]
        for t, q in enumerate(state[:, arm_joint_slice(arm)]):
            pos, rot = arm_model.tcp_pose(q)
            out[t, 9 * k : 9 * k + 9] = np.concatenate([pos, rot[:, 0], rot[:, 1]])
    return out[0] if single else out


_DERIVATIONS = {"ee_pose": tcp_pose_features}


def derived_observation(key: str, robot_state: np.ndarray) -> np.ndarray:
    """The value of derived key ``key`` for one step or a (T, ...) run of ``robot_state``."""
    if key not in _DERIVATIONS:
        raise KeyError(f"{key!r} is not a derived observation; derived keys: "
                       f"{sorted(_DERIVATIONS)}")
    return _DERIVATIONS[key](robot_state)
