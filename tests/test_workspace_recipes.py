"""The study's recipes compose and build their policies: sim_low_dim, and sim_image for every
variant of the thesis's comparison (the sweep the README runs)."""

import pytest
from helpers import TRAIN_CONFIG, compose_config

from diffpour.policy.loading import build_policy

COMPARISON = ("single_view", "multi_view", "multi_view_torque", "multi_view_residual_torque")


def _compose(*overrides):
    return compose_config(TRAIN_CONFIG, *overrides)


def test_sim_low_dim_sees_no_camera_and_learns_absolute_targets_from_noised_motion():
    cfg = _compose("+experiment=sim_low_dim")
    policy = build_policy(cfg)
    assert policy.rgb_keys == []
    assert set(policy.obs_shapes) == {"robot_state", "joint_torque", "object_state", "ee_pose",
                                      "pour_progress"}
    assert policy.action_representation == "absolute"
    # the inputs that carry the motion under way are noised in training, the containers not
    assert set(policy.obs_noise) == {"robot_state", "ee_pose", "joint_torque"}
    assert min(policy.obs_noise.values()) > 0
    assert cfg.training.max_train_minutes is not None
    assert cfg.task.name == "sim_pouring"


@pytest.mark.parametrize("variant", COMPARISON)
def test_sim_image_builds_every_variant_of_the_comparison(variant):
    cfg = _compose("+experiment=sim_image", f"obs={variant}")
    policy = build_policy(cfg)
    cameras = ["camera_0"] if variant == "single_view" else ["camera_0", "camera_1", "camera_2"]
    assert policy.rgb_keys == cameras
    assert ("joint_torque" in policy.obs_shapes) == ("torque" in variant)
    assert policy.obs_shapes["camera_0"] == (3, 96, 128)
    # All four variants learn from the same store and differ only in what they observe.
    assert cfg.task.dataset_path == _compose("+experiment=sim_image").task.dataset_path


@pytest.mark.parametrize("variant", COMPARISON)
def test_sim_image_noises_the_motion_inputs_each_variant_observes(variant):
    policy = build_policy(_compose("+experiment=sim_image", f"obs={variant}"))
    assert policy.action_representation == "absolute"
    expected = {"robot_state": 0.1, **({"joint_torque": 0.2} if "torque" in variant else {})}
    assert policy.obs_noise == expected


def test_recipe_noise_on_an_input_the_task_lacks_fails_naming_it():
    cfg = _compose("+experiment=sim_image", "+recipe_obs_noise.joint_torqe=0.2")
    with pytest.raises(ValueError, match=r"obs noise names \['joint_torqe'\].*sim_pouring"):
        build_policy(cfg)
