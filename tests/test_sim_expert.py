"""The scripted expert on the default task: it succeeds, in the thesis's order, conserving
grains, within the iiwa's joint speed limits, and the load of the filled container shows in
the left arm's joint torques.

A simulated pour is chaotic in the last bits of a float (the outcome of one seed can flip
with numpy's BLAS kernel), so no test hangs on one seed's outcome: the demonstration the
tests inspect is the first success among a few seeds, and success itself is asserted as a
rate over several seeds.
"""

import mujoco
import numpy as np
import pytest

import diffpour.sim  # noqa: F401  (selects headless rendering before mujoco loads)
from diffpour.sim.expert import SPEED_FRACTION, Phase, run_expert_episode
from diffpour.sim.pouring_env import JOINT_SPEED_LIMITS, PouringEnv
from diffpour.sim.scene import SceneConfig

pytestmark = pytest.mark.slow  # simulated demonstrations: about a minute, the seed sweep minutes

DEMO_SEEDS = (1, 2, 3)  # the first that succeeds is inspected
RATE_SEEDS = (4, 5, 6)


@pytest.fixture(scope="module")
def env():
    env = PouringEnv(cameras=())  # the default task; images are not needed here
    yield env
    env.close()


@pytest.fixture(scope="module")
def demo(env):
    """The first successful demonstration of DEMO_SEEDS (an expert that succeeds on 99 % of
    seeds fails all three with a probability of about 1e-6)."""
    outcomes = []
    for seed in DEMO_SEEDS:
        success, info, steps = run_expert_episode(env, seed=seed)
        if success:
            return success, info, steps
        outcomes.append((seed, info["failure_mode"], info["grains"]))
    pytest.fail(f"the expert failed on every seed of {DEMO_SEEDS}: {outcomes}")


def test_expert_succeeds_through_every_subtask(demo):
    success, info, steps = demo
    assert success, info
    assert all(info["subtasks"].values())
    assert info["failure_mode"] == "none"
    assert info["grains"]["target"] == info["grains"]["total"]


def test_phases_run_in_order_right_grasp_first(demo):
    _, _, steps = demo
    phases = np.array([s["phase"] for s in steps])
    assert np.all(np.diff(phases) >= 0)
    assert set(range(Phase.RIGHT_REACH, Phase.RETURN_HOME + 1)) <= set(phases.tolist())
    right_closed = np.flatnonzero(np.array([s["robot_state"][15] for s in steps]) > 0.5)
    left_closed = np.flatnonzero(np.array([s["robot_state"][14] for s in steps]) > 0.5)
    assert right_closed[0] < left_closed[0]


def test_grains_are_conserved_at_every_step(demo, env):
    _, info, steps = demo
    total = info["grains"]["total"]
    for s in steps:
        assert s["grains_source"] + s["grains_target"] + s["grains_flight"] + \
            s["grains_spilled"] == total
    start, end = steps[0], steps[-1]
    assert (start["grains_source"], start["grains_target"]) == (total, 0)
    assert end["grains_flight"] == 0 and end["grains_spilled"] == 0


def _step_at_end_of(steps, phase):
    return max(i for i, s in enumerate(steps) if s["phase"] == phase)


def test_left_torque_shows_the_filled_container(demo, env):
    _, info, steps = demo
    probe = mujoco.MjData(env.model)

    def load_torque(step):
        """Measured left-arm torque minus the arm's own gravity at the same posture."""
        probe.qpos[env.arm_qpos] = step["robot_state"][:14]
        mujoco.mj_forward(env.model, probe)
        return step["joint_torque"][:7] - probe.qfrc_gravcomp[env.arm_dof[:7]]

    grasped = steps[_step_at_end_of(steps, Phase.LEFT_GRASP)]  # closed, still on the table
    lifted = steps[_step_at_end_of(steps, Phase.LEFT_LIFT)]  # held in the air
    change = np.abs(load_torque(lifted) - load_torque(grasped))
    assert change.max() > 0.5  # Nm: measurable, as in the thesis's torque plots
    # The estimated wrench is no per-episode check: over 98 demonstrations its vertical
    # force at the lift ranged from 0.09 to 1.01 times the weight of cup and grains
    # (reports/expert_validation.md; its accuracy is the force benchmarks' business).
    assert np.isfinite(lifted["ee_wrench"]).all() and np.isfinite(grasped["ee_wrench"]).all()


def test_joint_speeds_stay_within_the_data_sheet_limits(demo, env):
    _, _, steps = demo
    limits = np.tile(JOINT_SPEED_LIMITS, 2)
    commanded = np.stack([s["action"][:14] for s in steps])
    measured = np.stack([s["robot_state"][:14] for s in steps])
    command_speed = np.abs(np.diff(commanded, axis=0)) / env.control_dt
    assert np.all(command_speed <= SPEED_FRACTION * limits + 1e-4)
    measured_speed = np.abs(np.diff(measured, axis=0)) / env.control_dt
    assert np.all(measured_speed <= limits)


def test_expert_succeeds_on_most_seeds(env):
    """At least 2 of 3 more seeds: at a 99 % success rate, 2 or more fail with a
    probability of 3e-4, on any CPU."""
    outcomes = {}
    for seed in RATE_SEEDS:
        success, info, _ = run_expert_episode(env, seed=seed, record=False)
        outcomes[seed] = "success" if success else (info["failure_mode"], info["grains"])
    assert sum(v == "success" for v in outcomes.values()) >= 2, outcomes


def test_the_source_is_carried_well_clear_of_the_targets_rim(demo):
    """While the upright source is over the target before the pour, its base stays 22 mm or
    more above the rim (version 5 kept 11-25 mm, median 20, and policies that followed it
    a little low struck the target)."""
    _, _, steps = demo
    source, target = SceneConfig().source, SceneConfig().target
    gaps = []
    for s in steps:
        if s["phase"] != Phase.APPROACH:
            continue
        obj = np.asarray(s["object_state"])
        src_pos, src_quat, tgt_pos = obj[0:3], obj[3:7], obj[7:10]
        upright = 1.0 - 2.0 * (src_quat[1] ** 2 + src_quat[2] ** 2) > np.cos(np.radians(20.0))
        over = np.linalg.norm(src_pos[:2] - tgt_pos[:2]) < source.outer_radius + target.outer_radius
        if upright and over:
            gaps.append(src_pos[2] - (tgt_pos[2] + target.height))
    assert gaps, "the source never came over the target"
    assert min(gaps) >= 0.022, min(gaps)
