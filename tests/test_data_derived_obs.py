"""ee_pose: derived from the joint state, the same in the dataset and in the rollouts."""

import numpy as np
import pytest
import torch

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.derived_obs import derived_observation
from diffpour.dataset.pouring_image_dataset import PouringImageDataset
from diffpour.dataset.shape_meta import shape_problems
from diffpour.dataset.synthetic import write_synthetic_pouring_dataset

SHAPE_META = {"obs": {"robot_state": {"shape": [16]}, "ee_pose": {"shape": [18]}},
              "action": {"shape": [16]}}


def _base_frame_pose(env, arm: str, q: np.ndarray):
    """The simulator's own TCP and flange, for joints q, in the arm's base frame."""
    import mujoco

    env.data.qpos[env.arm_qpos[7 * ("left", "right").index(arm):][:7]] = q
    mujoco.mj_kinematics(env.model, env.data)
    base = env.model.body(f"{arm}/link_0").id
    base_pos, base_rot = env.data.xpos[base], env.data.xmat[base].reshape(3, 3)
    tcp, _ = env.tcp_pose(arm)
    flange = env.data.site(f"{arm}/flange")
    return (base_rot.T @ (tcp - base_pos),
            base_rot.T @ flange.xmat.reshape(3, 3))


def test_ee_pose_is_the_simulated_tcp_in_each_arm_base_frame():
    from diffpour.sim.pouring_env import PouringEnv

    env = PouringEnv(cameras=())
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(3):
        state = np.concatenate([env.home_q + rng.uniform(-0.6, 0.6, 14), [0.0, 1.0]])
        features = derived_observation("ee_pose", state)
        assert features.shape == (18,) and features.dtype == np.float32
        for k, arm in enumerate(("left", "right")):
            pos, rot = _base_frame_pose(env, arm, state[7 * k : 7 * k + 7])
            np.testing.assert_allclose(features[9 * k : 9 * k + 3], pos, atol=1e-5)
            np.testing.assert_allclose(features[9 * k + 3 : 9 * k + 6], rot[:, 0], atol=1e-5)
            np.testing.assert_allclose(features[9 * k + 6 : 9 * k + 9], rot[:, 1], atol=1e-5)
    env.close()
    # A run of steps gives the same rows as the steps one by one.
    run = np.stack([state, state * 0.5])
    np.testing.assert_array_equal(derived_observation("ee_pose", run)[0], features)
    with pytest.raises(ValueError, match="robot_state"):
        derived_observation("ee_pose", np.zeros(7))
    with pytest.raises(KeyError, match="ee_pose"):
        derived_observation("joint_torque", state)


def test_dataset_derives_ee_pose_from_the_stored_joints(tmp_path):
    path = write_synthetic_pouring_dataset(tmp_path / "s.zarr", n_episodes=2, episode_length=20,
                                           cameras=(), seed=2)
    assert "ee_pose" not in ReplayBuffer.open(path)
    dataset = PouringImageDataset(path, SHAPE_META, horizon=4, n_obs_steps=2, n_action_steps=2)
    sample = dataset[5]["obs"]
    assert sample["ee_pose"].shape == (2, 18)
    expected = derived_observation("ee_pose", sample["robot_state"].numpy())
    torch.testing.assert_close(sample["ee_pose"], torch.from_numpy(expected))
    assert "ee_pose" in dataset.get_normalizer()


def test_a_derived_key_needs_the_joint_state_and_its_own_shape():
    specs = [type("Spec", (), {"key": "ee_pose", "shape": (18,), "type": "low_dim"})()]
    store = {"action": np.zeros((3, 16), np.float32)}
    assert shape_problems(store, specs, (16,)) == [
        "'ee_pose' is derived from 'data/robot_state', which the store lacks"]
    store["robot_state"] = np.zeros((3, 16), np.float32)
    assert shape_problems(store, specs, (16,)) == []
    specs[0].shape = (9,)
    assert "derived with shape [18]" in shape_problems(store, specs, (16,))[0]


def test_rollouts_feed_the_policy_the_same_ee_pose(tmp_path):
    from diffpour.env_runner.sim_pouring_runner import SimPouringRunner
    from diffpour.sim.pouring_env import PouringEnv

    env = PouringEnv(cameras=())
    obs = env.reset(seed=4)
    env.close()
    runner = SimPouringRunner(tmp_path, SHAPE_META, n_obs_steps=2, n_action_steps=2)
    seen = runner._observe(obs)
    np.testing.assert_array_equal(seen["ee_pose"], derived_observation("ee_pose",
                                                                      obs["robot_state"]))
    assert "ee_pose" not in obs
