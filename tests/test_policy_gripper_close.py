"""gripper_close_threshold: closing gripper commands are executed fully closed, nothing else
changes, and a setting the action cannot take is refused by name."""

import pytest
import torch
from helpers import seeded, tiny_policy, tiny_scheduler

from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer

META = {
    "obs": {"robot_state": {"shape": [16], "type": "low_dim"}},
    "action": {"shape": [16], "joint_dims": 14},
}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _predict(threshold):
    """A policy whose model predicts the clean sample 0.3 for the joints and 0.4 / 0.8 for
    the two grippers, whatever it observes."""
    policy = tiny_policy(META, tiny_scheduler("ddpm", "sample"), gripper_close_threshold=threshold)
    obs = {"robot_state": torch.randn(2, 3, 16, generator=seeded(1))}
    normalizer = LinearNormalizer()
    normalizer.fit({"robot_state": obs["robot_state"].reshape(-1, 16)})
    normalizer["action"] = SingleFieldLinearNormalizer.create_identity()
    policy.set_normalizer(normalizer)
    conv = policy.model.final_conv[1]
    torch.nn.init.zeros_(conv.weight)
    with torch.no_grad():
        conv.bias.copy_(torch.tensor([0.3] * 14 + [0.4, 0.8]))
    return policy.eval().predict_action(obs, generator=seeded(0), num_inference_steps=4)


def test_closing_gripper_commands_are_executed_fully_closed():
    plain, closed = _predict(None), _predict(0.5)
    torch.testing.assert_close(plain["action_pred"][..., 15], torch.full((2, 8), 0.8))
    assert torch.all(closed["action_pred"][..., 15] == 1.0)
    assert torch.all(closed["action"][..., 15] == 1.0)
    # the opening gripper and every joint target are what the model predicted
    torch.testing.assert_close(closed["action_pred"][..., :15], plain["action_pred"][..., :15])


@pytest.mark.parametrize("threshold, meta, match", [
    (1.5, META, r"gripper_close_threshold must be in \(0, 1\), found 1.5"),
    (0.5, {**META, "action": {"shape": [16]}}, r"needs shape_meta.action.joint_dims"),
])
def test_a_threshold_the_action_cannot_take_is_refused(threshold, meta, match):
    with pytest.raises(ValueError, match=match):
        tiny_policy(meta, gripper_close_threshold=threshold)
