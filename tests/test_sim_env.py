"""PouringEnv: observation schema, actions, randomization, torque sensing, grain counts."""

from pathlib import Path

import numpy as np
import pytest

import diffpour.sim  # noqa: F401  (selects headless rendering before mujoco loads)
from diffpour.sim.pouring_env import PouringEnv


@pytest.fixture(scope="module")
def env():
    env = PouringEnv(image_size=(48, 64), n_grains=(30, 40))
    yield env
    env.close()


def hold_action(env, grip=(0.0, 0.0)):
    return np.concatenate([env.data.qpos[env.arm_qpos], grip]).astype(np.float32)


def test_observation_schema(env):
    obs = env.reset(seed=3)
    for cam in ("camera_0", "camera_1", "camera_2"):
        assert obs[cam].shape == (48, 64, 3) and obs[cam].dtype == np.uint8
        assert obs[cam].std() > 5.0  # a rendered scene, not a blank frame
    assert obs["robot_state"].shape == (16,) and obs["robot_state"].dtype == np.float32
    assert obs["joint_torque"].shape == (14,) and obs["ee_wrench"].shape == (12,)
    np.testing.assert_allclose(obs["robot_state"][:14], env.home_q, atol=5e-3)
    obs2, reward, terminated, truncated, info = env.step(hold_action(env))
    assert obs2["timestamp"] == pytest.approx(obs["timestamp"] + 0.1)
    assert not terminated and not truncated and 0.0 <= reward <= 1.0
    assert set(info["subtasks"]) == {"right_grasp", "left_grasp", "start_pouring", "success"}
    assert info["object_state"].shape == (14,)


def test_bad_actions_are_refused(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action shape"):
        env.step(np.zeros(14))
    bad = hold_action(env)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)


def test_joint_targets_are_tracked(env):
    env.reset(seed=1)
    target = hold_action(env)
    target[1] += 0.15  # left A2
    target[9] -= 0.1  # right A3
    for _ in range(15):
        obs, *_ = env.step(target)
    np.testing.assert_allclose(obs["robot_state"][:14], target[:14], atol=5e-3)


def test_interpolated_targets_ramp_over_the_control_period():
    """Held, a new target is reached quickly; ramped, the arm follows the ramp (half a step
    behind after one period) and settles on the same target."""
    moved = {}
    for interpolate in (False, True):
        e = PouringEnv(cameras=(), n_grains=(10, 10), interpolate_targets=interpolate)
        e.reset(seed=1)
        target = hold_action(e)
        start = e.robot_state()[1]
        target[1] += 0.05  # left A2
        first, *_ = e.step(target)
        for _ in range(10):
            obs, *_ = e.step(target)
        np.testing.assert_allclose(e.data.ctrl[e.arm_act], target[:14], atol=1e-9)
        np.testing.assert_allclose(obs["robot_state"][:14], target[:14], atol=5e-3)
        moved[interpolate] = (first["robot_state"][1] - start) / 0.05
    assert moved[True] < 0.8 * moved[False]


def test_reset_randomizes_per_seed_and_reproduces(env):
    env.reset(seed=11)
    first = (env.object_state().copy(), env.n_active, env.fill_mass)
    env.reset(seed=12)
    second = (env.object_state().copy(), env.n_active, env.fill_mass)
    env.reset(seed=11)
    again = (env.object_state().copy(), env.n_active, env.fill_mass)
    assert not np.allclose(first[0][:3], second[0][:3])
    assert first[2] != second[2]
    np.testing.assert_allclose(first[0], again[0], atol=1e-6)
    assert first[1:] == again[1:]
    assert 0.10 <= first[2] <= 0.30


def test_grains_start_in_the_source_and_are_conserved(env):
    env.reset(seed=5)
    counts = env.info()["grains"]
    assert counts["source"] == counts["total"] == env.n_active
    # Knock three grains out onto the table: still every grain is counted exactly once.
    for i in range(3):
        adr = env.grain_qpos[i]
        env.data.qpos[adr : adr + 3] = [0.45 + 0.03 * i, 0.0, 0.01]
    for _ in range(5):
        _, _, _, _, info = env.step(hold_action(env))
    g = info["grains"]
    assert g["source"] + g["target"] + g["flight"] + g["spilled"] == g["total"]
    assert g["spilled"] == 3 and g["source"] == g["total"] - 3


def test_info_gives_the_sources_pose_against_the_targets_rim(env):
    env.reset(seed=5)
    pose = env.info()["pour_pose"]
    scene = env.config.scene
    # Both cups stand upright on the table at the start, apart.
    assert pose["tilt_deg"] < 2.0
    assert abs(pose["mouth_above_rim"] - (scene.source.height - scene.target.height)) < 0.005
    src, tgt = env.container_pose("source")[0], env.container_pose("target")[0]
    assert abs(pose["mouth_axis_distance"] - np.linalg.norm(src[:2] - tgt[:2])) < 0.005


def test_torque_noise_and_filter_are_configurable():
    quiet = PouringEnv(cameras=(), n_grains=(10, 10), torque_noise_std=0.0)
    noisy = PouringEnv(cameras=(), n_grains=(10, 10), torque_noise_std=2.0,
                       torque_lowpass_hz=None)
    spreads = []
    for e in (quiet, noisy):
        e.reset(seed=2)
        torques = [e.step(hold_action(e))[0]["joint_torque"] for _ in range(10)]
        spreads.append(np.std(np.array(torques), axis=0).mean())
    assert spreads[0] < 0.05
    assert spreads[1] > 1.0


# 170 control steps of a trained policy's rollout on seed 1,000,001 whose left hand comes
# down on the filled source's rim instead of around it (steps ~138-168), as recorded.
STRIKE_ACTIONS = Path(__file__).parent / "data" / "left_hand_strikes_source_seed1000001.npy"


def test_a_struck_source_keeps_its_grains_inside_its_walls():
    """The solver must converge through a strike: unconverged, it pushed grains out through
    the cup's wall (17 in this replay with at most 50 iterations), which ended the trial as a
    spill a real cup would not have."""
    env = PouringEnv(cameras=(), terminate_on_failure=False)
    env.reset(seed=1_000_001)
    geom = env.config.scene.source
    through_wall, max_tilt, was_inside = 0, 0.0, None
    for action in np.load(STRIKE_ACTIONS):
        env.step(action)
        pos, rot = env.container_pose("source")
        local = (env.grain_positions() - pos) @ rot
        radial, height = np.hypot(local[:, 0], local[:, 1]), local[:, 2]
        inside = (radial < geom.inner_radius + 0.002) & (height < geom.height + 0.015)
        if was_inside is not None:
            # Left the cup between two control steps while below its rim: through a wall.
            through_wall += int((was_inside & ~inside & (height < geom.height - 0.01)).sum())
        was_inside = inside
        max_tilt = max(max_tilt, float(np.degrees(np.arccos(np.clip(rot[2, 2], -1, 1)))))
    spilled = env.info()["grains"]["spilled"]
    env.close()
    assert max_tilt > 3.0, "the replay no longer strikes the source"
    assert through_wall == 0
    assert spilled == 0
