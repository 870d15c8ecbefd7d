"""What the diffusion model predicts: absolute joint targets, or targets relative to the
current joint position.

``action`` and ``robot_state`` share the order [left q1..q7, right q1..q7, left gripper,
right gripper]; the task's ``shape_meta.action.joint_dims`` (14) says how many leading
dimensions are joint positions. With ``relative``, those dimensions of every action in a
chunk are stored minus the joint position of the current observation (the last of the
``n_obs_steps`` observation steps); the gripper commands stay absolute.

The policy converts in both directions (``compute_loss`` trains on relative chunks,
``predict_action`` returns absolute targets) and the dataset fits the action normalizer on
relative chunks, so batches, env runners and the policy server only ever see absolute
targets.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

ACTION_REPRESENTATIONS = ("absolute", "relative")
STATE_KEY = "robot_state"


def check_action_representation(representation: str, shape_meta: Mapping, where: str = "") -> int:
    """Validate ``representation`` against ``shape_meta``; return how many leading action
    dimensions are relative to the current joint state (0 for ``absolute``)."""
    if representation not in ACTION_REPRESENTATIONS:
        raise ValueError(
            f"{where}action_representation must be one of {ACTION_REPRESENTATIONS}, "
            f"found {representation!r}"
        )
    if representation == "absolute":
        return 0
    obs = shape_meta["obs"]
    if STATE_KEY not in obs:
        raise ValueError(
            f"{where}action_representation='relative' needs '{STATE_KEY}' among the "
            f"observation keys (the current joint position), found {list(obs)}"
        )
    action_dim = int(shape_meta["action"]["shape"][0])
    state_dim = int(obs[STATE_KEY]["shape"][0])
    return joint_dims_of(shape_meta, min(action_dim, state_dim),
                         f"{where}action_representation='relative'")


def joint_dims_of(shape_meta: Mapping, most: int, needed_by: str) -> int:
    """``shape_meta.action.joint_dims``, the number of leading action dims that are joint
    positions, checked to lie in [1, ``most``]; ``needed_by`` names what asks for it."""
    joint_dims = shape_meta["action"].get("joint_dims")
    if joint_dims is None or not 0 < int(joint_dims) <= most:
        raise ValueError(
            f"{needed_by} needs shape_meta.action.joint_dims, the number of leading action "
            f"dims that are joint positions (in [1, {most}]), found {joint_dims!r}"
        )
    return int(joint_dims)


def _shift(action: torch.Tensor, state: torch.Tensor, joint_dims: int, sign: int):
    joints = action[..., :joint_dims] + sign * state[..., None, :joint_dims].to(action.dtype)
    return torch.cat([joints, action[..., joint_dims:]], dim=-1)


def to_relative(action: torch.Tensor, state: torch.Tensor, joint_dims: int) -> torch.Tensor:
    """Absolute chunk (..., T, Da) -> relative to ``state`` (..., Ds), the current state."""
    return _shift(action, state, joint_dims, -1)


def to_absolute(action: torch.Tensor, state: torch.Tensor, joint_dims: int) -> torch.Tensor:
    """Inverse of :func:`to_relative`."""
    return _shift(action, state, joint_dims, 1)
