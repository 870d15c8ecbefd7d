"""A small, learnable dataset in the ``kuka_pouring`` schema, made without the simulator.

Every episode is a smooth dual-arm trajectory: the right gripper closes first (holding
the target), then the left (grasping the source) and the left wrist rolls to pour.
Torques follow a gravity-like function of the joint angles plus the held load; actions are
the next state; camera frames show coloured blobs whose positions follow the joints and
whose size follows the grippers, so a policy can read the state from pixels.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.common.schema import (
    ACTION,
    ARMS,
    CAMERAS,
    EE_WRENCH,
    EE_WRENCH_DIM,
    JOINT_TORQUE,
    JOINTS_PER_ARM,
    N_ARM_JOINTS,
    ROBOT_STATE,
    TIMESTAMP,
    arm_joint_slice,
    gripper_column,
    joint_column,
    wrench_slice,
)

FPS = 10.0
# Per-joint gravity-torque gains [Nm] of a 7-DoF arm (larger at the shoulder).
_GRAVITY_GAIN = np.array([0.5, 30.0, 1.0, 15.0, 0.6, 3.0, 0.2])
_BACKGROUNDS = ((60, 60, 70), (85, 70, 55), (55, 80, 65))  # one tint per camera


def _ramp(t: np.ndarray, centre: float, width: float) -> np.ndarray:
    """Smooth 0 -> 1 step (a gripper closing)."""
    return 1.0 / (1.0 + np.exp(-(t - centre) / width))


def _episode_states(rng: np.random.Generator, length: int) -> np.ndarray:
    """(T, 16) joint positions [rad] and gripper commands, smooth in time."""
    t = np.linspace(0.0, 1.0, length)
    base = rng.uniform(-0.6, 0.6, size=N_ARM_JOINTS)
    amp = rng.uniform(0.15, 0.5, size=N_ARM_JOINTS)
    freq = rng.uniform(0.3, 1.0, size=N_ARM_JOINTS)
    phase = rng.uniform(0.0, 2 * np.pi, size=N_ARM_JOINTS)
    q = base + amp * np.sin(2 * np.pi * freq * t[:, None] + phase)
    right_close = _ramp(t, rng.uniform(0.15, 0.3), 0.03)
    left_close = _ramp(t, rng.uniform(0.35, 0.5), 0.03)
    # The pour: the left wrist (q7) rolls once the source is grasped.
    q[:, joint_column("left", JOINTS_PER_ARM)] += 1.5 * left_close * _ramp(t, 0.65, 0.05)
    return np.concatenate([q, left_close[:, None], right_close[:, None]], axis=1)


def _torques(state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(T, 14) gravity-like torque of both arms plus the weight of a held container."""
    out = []
    for arm in ARMS:
        q = state[:, arm_joint_slice(arm)]
        grip_col = gripper_column(arm)
        load = 1.0 + 0.6 * state[:, grip_col : grip_col + 1]  # container adds weight
        tau = _GRAVITY_GAIN * load * np.sin(np.cumsum(q, axis=1))
        out.append(tau)
    tau = np.concatenate(out, axis=1)
    return tau + rng.normal(0.0, 0.05, size=tau.shape)


def _wrench(state: np.ndarray, torque: np.ndarray) -> np.ndarray:
    """(T, 12) per-arm force/torque: the held container's weight, tilted by the wrist."""
    t = len(state)
    wrench = np.zeros((t, EE_WRENCH_DIM))
    for arm in ARMS:
        wrist = joint_column(arm, JOINTS_PER_ARM)
        roll = state[:, wrist]
        weight = 9.81 * 0.8 * state[:, gripper_column(arm)]
        arm_wrench = wrench[:, wrench_slice(arm)]  # a view: [Fx Fy Fz Tx Ty Tz]
        arm_wrench[:, 1] = weight * np.sin(roll)
        arm_wrench[:, 2] = -weight * np.cos(roll)
        arm_wrench[:, 3] = 0.05 * torque[:, wrist]
    return wrench


def _render(state: np.ndarray, camera_index: int, image_shape: tuple[int, int]) -> np.ndarray:
    """(T, H, W, 3) uint8: a red blob for the left arm, green for the right, blue for the
    poured wrist; each camera maps a different joint pair to the image plane."""
    h, w = image_shape
    frames = np.empty((len(state), h, w, 3), dtype=np.uint8)
    frames[:] = _BACKGROUNDS[camera_index % len(_BACKGROUNDS)]
    j = camera_index % 3  # which shoulder/elbow pair this camera "sees"
    radius = max(2, min(h, w) // 10)
    for i, s in enumerate(state):
        frame = frames[i]
        for arm, colour in zip(ARMS, ((220, 40, 40), (40, 220, 40)), strict=True):
            first = arm_joint_slice(arm).start
            qa, qb = s[first + j], s[first + j + 3]
            cx = int(w * (0.5 + 0.4 * np.sin(qa)))
            cy = int(h * (0.5 + 0.4 * np.sin(qb)))
            r = int(radius * (1.0 + 0.8 * s[gripper_column(arm)]))
            cv2.circle(frame, (cx, cy), r, colour, thickness=-1)
        roll = s[joint_column("left", JOINTS_PER_ARM)]
        px = int(w * (0.5 + 0.45 * np.cos(roll)))
        py = int(h * (0.5 + 0.45 * np.sin(roll)))
        cv2.circle(frame, (px, py), max(1, radius // 2), (40, 40, 230), thickness=-1)
    return frames


def make_synthetic_episode(
    rng: np.random.Generator,
    episode_length: int = 40,
    image_shape: tuple[int, int] = (240, 320),
    cameras: Sequence[str] = CAMERAS,
    start_time: float = 0.0,
    include_wrench: bool = True,
) -> dict[str, np.ndarray]:
    """One episode as ``{key: (T, ...) array}`` with the kuka_pouring dtypes."""
    if episode_length < 2:
        raise ValueError(f"episode_length must be >= 2, found {episode_length}")
    state = _episode_states(rng, episode_length)
    torque = _torques(state, rng)
    action = np.concatenate([state[1:], state[-1:]], axis=0)  # target = next state
    episode = {}
    for c, name in enumerate(cameras):
        episode[name] = _render(state, c, tuple(image_shape))
    episode[ROBOT_STATE] = state.astype(np.float32)
    episode[JOINT_TORQUE] = torque.astype(np.float32)
    episode[ACTION] = action.astype(np.float32)
    if include_wrench:
        episode[EE_WRENCH] = _wrench(state, torque).astype(np.float32)
    episode[TIMESTAMP] = start_time + np.arange(episode_length, dtype=np.float64) / FPS
    return episode


def write_synthetic_pouring_dataset(
    path: str | os.PathLike,
    n_episodes: int = 4,
    episode_length: int = 40,
    image_shape: tuple[int, int] = (240, 320),
    cameras: Sequence[str] = CAMERAS,
    seed: int = 0,
    include_wrench: bool = True,
    length_jitter: int = 0,
    progress: bool | None = None,
) -> str:
    """Write a zarr replay buffer at ``path`` (must not hold a store yet); returns ``path``.

    ``length_jitter`` varies each episode's length by up to that many steps.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, found {n_episodes}")
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer.create(path)
    if progress is None:
        progress = n_episodes * episode_length * len(cameras) * image_shape[0] > 2_000_000
    start_time = 0.0
    for _ in tqdm(range(n_episodes), desc="synthetic episodes", disable=not progress):
        jitter = int(rng.integers(-length_jitter, length_jitter + 1)) if length_jitter else 0
        length = max(2, episode_length + jitter)
        episode = make_synthetic_episode(
            rng, length, image_shape, cameras, start_time, include_wrench
        )
        buffer.add_episode(episode)
        start_time += length / FPS + 5.0  # a reset pause between demonstrations
    buffer.attrs["source"] = "synthetic"
    buffer.attrs["fps"] = FPS
    return str(Path(path))
