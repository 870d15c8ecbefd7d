"""object_sensitivity: the demonstrations' gain and a policy's response to a moved container."""

import numpy as np
import pytest
import torch

from diffpour.analysis.object_sensitivity import (
    close_steps,
    container_xy_columns,
    demonstration_gain,
    hand_xy,
    policy_response,
)
from diffpour.common.schema import ACTION_DIM, OBJECT_STATE_DIM, arm_joint_slice, gripper_column


def _episodes(rng, n_episodes=6, length=20, close_at=12, follow=1.0):
    """Episodes whose right-arm command at each step is one random posture per episode, and
    whose target container starts at ``follow`` x that posture's hand position."""
    action = np.zeros((n_episodes * length, ACTION_DIM), np.float32)
    objects = np.zeros((n_episodes * length, OBJECT_STATE_DIM), np.float32)
    joints = arm_joint_slice("right")
    for e in range(n_episodes):
        rows = slice(e * length, (e + 1) * length)
        posture = rng.uniform(-0.6, 0.6, 7) + np.array([0, 0.6, 0, -1.2, 0, 0.8, 0])
        action[rows, joints] = posture
        action[e * length + close_at:(e + 1) * length, gripper_column("right")] = 1.0
        objects[rows, container_xy_columns("right")] = follow * hand_xy(posture[None], "right")
    ends = np.arange(1, n_episodes + 1) * length
    return action, objects, ends


def test_close_steps_and_a_container_followed_exactly_gives_gain_one():
    action, objects, ends = _episodes(np.random.default_rng(0))
    assert list(close_steps(action, ends, "right")) == [12 + 20 * e for e in range(6)]
    gain = demonstration_gain(action, objects, ends, "right", offset=-3)
    assert gain == pytest.approx(1.0, abs=1e-3)
    half = demonstration_gain(*_episodes(np.random.default_rng(0), follow=2.0), "right", -3)
    assert half == pytest.approx(0.5, abs=1e-3)


def test_an_episode_without_a_close_is_named():
    action, objects, ends = _episodes(np.random.default_rng(1))
    action[:20, gripper_column("right")] = 0.0
    with pytest.raises(ValueError, match=r"steps 0\.\.20 never closes the right gripper"):
        close_steps(action, ends, "right")


class _FixedPolicy:
    """Returns the same chunk whatever it sees; records the object_state it was given."""

    def __init__(self, chunk):
        self.chunk, self.seen = chunk, []

    def predict_action(self, obs, generator=None, num_inference_steps=None):
        self.seen.append(obs["object_state"].clone())
        batch = obs["object_state"].shape[0]
        return {"action": self.chunk.expand(batch, -1, -1)}


def test_a_policy_that_ignores_the_container_has_gain_zero_and_only_its_columns_move():
    chunk = torch.zeros(1, 6, ACTION_DIM)
    chunk[..., arm_joint_slice("right")] = torch.tensor([0, 0.6, 0, -1.2, 0, 0.8, 0])
    policy = _FixedPolicy(chunk)
    obs = {"object_state": torch.rand(3, 2, OBJECT_STATE_DIM)}
    out = policy_response(policy, obs, "right", shift=0.03, num_inference_steps=1)
    np.testing.assert_allclose(out["gain"], 0.0)
    base, moved_x, moved_y = policy.seen
    delta_x, delta_y = moved_x - base, moved_y - base
    x_col = container_xy_columns("right").start
    assert torch.allclose(delta_x[..., x_col], torch.tensor(0.03))
    assert torch.allclose(delta_y[..., x_col + 1], torch.tensor(0.03))
    assert delta_x.abs().sum() == pytest.approx(0.03 * 6, rel=1e-4)  # 3 trials x 2 steps
