"""The action safety filter in the simulated rollouts: off by default, counted when on."""

from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from diffpour.env_runner.sim_pouring_runner import SimPouringRunner
from diffpour.safety.action_safety import ActionSafetyConfig, ActionSafetyFilter
from diffpour.workspace.evaluate import apply_overrides

REPO = Path(__file__).resolve().parents[1]

LOW_DIM_META = {
    "obs": {"robot_state": {"shape": [16], "type": "low_dim"},
            "joint_torque": {"shape": [14], "type": "low_dim"}},
    "action": {"shape": [16]},
}
ENV = {"n_grains": (20, 20), "terminate_on_failure": False}
N_OBS, N_ACTION = 2, 2  # the second call sees the states after steps 1 and 2


class JumpPolicy:
    """Commands the left arm 0.5 rad away on every joint and both grippers shut, at once."""

    device = torch.device("cpu")

    def __init__(self):
        self.seen = []  # robot_state histories given

    def eval(self):
        return self

    def predict_action(self, obs_dict, num_inference_steps=None):
        state = obs_dict["robot_state"][:, -1]
        self.seen.append(obs_dict["robot_state"][0].numpy().copy())
        target = state.clone()
        target[:, :7] += 0.5
        target[:, 14:16] = 1.0
        return {"action": target[:, None].repeat(1, N_ACTION, 1)}


def rollout(tmp_path, **kwargs):
    policy = JumpPolicy()
    runner = SimPouringRunner(tmp_path, LOW_DIM_META, n_obs_steps=N_OBS, n_action_steps=N_ACTION,
                              n_trials=1, max_steps=2 * N_ACTION, n_workers=1, n_videos=0,
                              env_kwargs=ENV, show_progress=False, **kwargs)
    metrics = runner.run(policy)
    return policy, metrics, runner.last_summary


@pytest.fixture(scope="module")
def unfiltered(tmp_path_factory):
    return rollout(tmp_path_factory.mktemp("unfiltered"))


def test_without_the_filter_the_rollout_commands_what_the_policy_predicts(unfiltered, tmp_path):
    policy, metrics, summary = unfiltered
    np.testing.assert_array_equal(policy.seen[1][:, 14:16], 1.0)  # shut in one period
    assert "safety" not in summary and "test/safety_intervened_step_rate" not in metrics
    assert "safety" not in summary["trials"][0]
    # The task config's setting (enabled: false) is no filter at all, as without one.
    runner = SimPouringRunner(tmp_path, LOW_DIM_META, N_OBS, N_ACTION, safety={"enabled": False})
    assert runner.safety is None


def test_enabled_filter_limits_what_the_arms_are_sent_and_counts_it(unfiltered, tmp_path):
    policy, metrics, summary = rollout(tmp_path, safety={"enabled": True})
    reference = ActionSafetyFilter()
    start, (s1, s2) = policy.seen[0][-1], policy.seen[1]
    # robot_state holds the gripper commands sent: they close at the filter's rate.
    for k, state in ((1, s1), (2, s2)):
        expected = np.minimum(start[14:16] + k * reference.max_gripper_step, 1.0)
        np.testing.assert_allclose(state[14:16], expected, atol=1e-6)
    # The measured joints follow the servo, which lags and overshoots a sent step by up to a
    # third here: filtered, the left arm's fastest joint moves about one step limit a period;
    # unfiltered, more than twice that.
    def fastest(a, b):
        return (np.abs(b[:7] - a[:7]) / reference.max_joint_step[:7]).max()

    assert fastest(start, s1) <= 1.5 and fastest(s1, s2) <= 1.5
    assert fastest(start, unfiltered[0].seen[1][0]) > 2.0
    report = summary["safety"]
    assert report["steps"] == 2 * N_ACTION and report["intervened_steps"] == 2 * N_ACTION
    assert report["interventions"]["joint_step"] == 2 * N_ACTION
    assert report["interventions"]["gripper_rate"] == 2 * N_ACTION
    assert report["held_steps"] == 0 and summary["trials"][0]["safety"] == report
    assert metrics["test/safety_intervened_step_rate"] == 1.0


def test_eval_switches_the_filter_on_for_a_checkpoint_that_predates_it():
    overrides = ["checkpoint=x.ckpt", "task.eval_runner.safety.enabled=true"]
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        composed = compose("eval", overrides=overrides)
    stored = OmegaConf.create({"task": {"eval_runner": {"n_trials": 20}}})  # no safety node
    apply_overrides(stored, composed, overrides)
    safety = ActionSafetyConfig.from_config(stored.task.eval_runner.safety)
    assert safety == ActionSafetyConfig()  # enabled, the robot's settings
