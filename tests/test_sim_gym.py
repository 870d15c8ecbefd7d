"""PouringGymEnv: gymnasium's checker, registration, spaces, clipping, and PouringEnv unchanged."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import diffpour.sim.gym_env  # noqa: F401  (registers diffpour/DualArmPouring-v0)
from diffpour.sim.gym_env import ENV_ID, PouringGymEnv
from diffpour.sim.pouring_env import PouringEnv, PouringEnvConfig

KWARGS = {"cameras": ("camera_0",), "image_size": (24, 32), "n_grains": (30, 40)}
# What check_env says of any Box that is unbounded or not in [-1, 1]: true of these spaces.
SPACE_LIMIT_WARNINGS = ("infinity", "symmetric and normalized")


@pytest.fixture(scope="module")
def env():
    env = gymnasium.make(ENV_ID, render_mode="rgb_array", **KWARGS)
    yield env
    env.close()


def hold_action(env):
    """The home posture with open grippers, as float32 like the action space."""
    return np.concatenate([env.unwrapped.pouring_env.home_q, [0.0, 0.0]]).astype(np.float32)


def test_gymnasium_env_checker_passes(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    other = [str(w.message) for w in caught
             if not any(s in str(w.message) for s in SPACE_LIMIT_WARNINGS)]
    assert other == []


def test_make_registers_spaces_and_render(env):
    assert env.spec.id == ENV_ID
    assert env.spec.entry_point == "diffpour.sim.gym_env:PouringGymEnv"
    assert env.spec.max_episode_steps == PouringEnvConfig().max_steps
    assert isinstance(env.unwrapped, PouringGymEnv)
    assert env.metadata["render_fps"] == 10.0
    space = env.observation_space
    assert set(space) == {"camera_0", "robot_state", "joint_torque", "ee_wrench",
                          "object_state", "timestamp"}
    assert space["camera_0"].shape == (24, 32, 3) and space["camera_0"].dtype == np.uint8
    assert env.action_space.shape == (16,)
    np.testing.assert_array_equal(env.action_space.low[14:], 0.0)
    np.testing.assert_array_equal(env.action_space.high[14:], 1.0)

    obs, info = env.reset(seed=3)
    assert obs in space and "subtasks" in info
    env.action_space.seed(0)
    for action in (hold_action(env), env.action_space.sample(), env.action_space.sample()):
        obs, reward, terminated, truncated, info = env.step(action)
        assert obs in space
        assert isinstance(reward, float) and 0.0 <= reward <= 1.0
        assert not terminated and not truncated
    frame = env.render()
    assert frame.shape == (24, 32, 3) and frame.dtype == np.uint8 and frame.std() > 1.0


def test_actions_outside_the_space_are_clipped_bad_ones_refused(env):
    model = env.unwrapped.pouring_env.model
    joint_high = model.jnt_range[model.actuator_trnid[env.unwrapped.pouring_env.arm_act, 0], 1]
    inside = hold_action(env).astype(np.float64)
    inside[0], inside[14] = joint_high[0], 1.0
    outside = inside.copy()
    outside[0], outside[14] = joint_high[0] + 0.5, 1.7
    assert outside not in env.action_space

    env.reset(seed=5)
    obs_outside = env.step(outside)[0]
    env.reset(seed=5)
    obs_inside = env.step(inside)[0]
    for key in obs_inside:
        np.testing.assert_array_equal(obs_outside[key], obs_inside[key], err_msg=key)

    with pytest.raises(ValueError, match="action shape"):
        env.step(np.zeros(14, dtype=np.float32))
    nan = hold_action(env)
    nan[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(nan)


def test_same_seed_same_episode_as_pouring_env(env):
    direct = PouringEnv(**KWARGS)
    try:
        expected = [(direct.reset(seed=7), None, None, None, direct.info())]
        for _ in range(3):
            expected.append(direct.step(hold_action(env)))
    finally:
        direct.close()
    obs, info = env.reset(seed=7)
    got = [(obs, None, None, None, info)]
    for _ in range(3):
        got.append(env.step(hold_action(env)))
    for (obs_d, rew_d, term_d, trunc_d, info_d), (obs_g, rew_g, term_g, trunc_g, info_g) in zip(
        expected, got, strict=True
    ):
        assert set(obs_d) == set(obs_g)
        for key in obs_d:
            if key == "timestamp":
                assert obs_g[key].shape == (1,) and obs_g[key][0] == obs_d[key]
            else:
                np.testing.assert_array_equal(obs_g[key], obs_d[key], err_msg=key)
        assert (rew_g, term_g, trunc_g) == (rew_d, term_d, trunc_d)
        assert gymnasium.utils.env_checker.data_equivalence(info_g, info_d, exact=True)


def test_bad_arguments_are_refused(env):
    with pytest.raises(ValueError, match="render_mode"):
        PouringGymEnv(render_mode="human")
    with pytest.raises(ValueError, match="no options"):
        env.reset(seed=1, options={"fill": 0.2})
