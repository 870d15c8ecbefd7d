"""Perturbed (DART) demonstrations: the offset process, and a store that mixes plain and
perturbed episodes with the real simulator."""

import numpy as np
import pytest

from diffpour.common import schema
from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.sim.collect import ATTRS_KEY, collect_demonstrations
from diffpour.sim.expert import Phase
from diffpour.sim.perturbation import (
    CommandOffsets,
    CommandPerturbation,
    source_shift_before_grasp,
)

DT = 0.1
LEFT = schema.arm_joint_slice("left")
RIGHT = schema.arm_joint_slice("right")


def _offsets(step_phases, seed=0, **settings):
    process = CommandOffsets(CommandPerturbation(**settings), seed, DT)
    return np.array([process.next(int(p)) for p in step_phases])


def test_only_the_reaching_arm_is_disturbed_and_its_offset_decays_after():
    phases = [Phase.RIGHT_REACH] * 10 + [Phase.LEFT_REACH] * 60 + [Phase.LEFT_GRASP] * 20
    out = _offsets(phases, std=0.03, time_constant=0.5, fade_distance=0.0)
    assert np.all(out[:10] == 0.0)  # the right reach is not perturbed by default
    assert np.all(out[:, RIGHT] == 0.0) and np.all(out[:, schema.GRIPPERS] == 0.0)
    assert np.all(np.abs(out[10:70, LEFT]).max(axis=0) > 0.005)
    # After the reach the offset decays without new draws: exp(-dt / tau) per step.
    np.testing.assert_allclose(out[71:, LEFT], out[70:-1, LEFT] * np.exp(-DT / 0.5))


def test_the_pours_phases_disturb_the_left_arm_and_placing_the_right():
    steps = [Phase.APPROACH] * 20 + [Phase.POUR] * 20 + [Phase.PLACE] * 20
    out = _offsets(steps, std=0.03, fade_distance=0.0,
                   phases=("APPROACH", "POUR", "WAIT", "UPRIGHT", "PLACE"))
    assert np.all(out[:40, RIGHT] == 0.0) and np.all(np.abs(out[:40, LEFT]).max(axis=0) > 0.005)
    assert np.all(np.abs(out[40:, RIGHT]).max(axis=0) > 0.005)
    np.testing.assert_allclose(out[41:, LEFT], out[40:-1, LEFT] * np.exp(-DT / 0.5))


def test_the_offset_has_the_requested_spread_and_follows_the_seed():
    phases = [Phase.LEFT_REACH] * 4000
    out = _offsets(phases, std=0.02, time_constant=0.3, fade_distance=0.0)[100:, LEFT]
    assert out.std() == pytest.approx(0.02, rel=0.15)
    lag = np.corrcoef(out[1:].ravel(), out[:-1].ravel())[0, 1]
    assert lag == pytest.approx(np.exp(-DT / 0.3), abs=0.05)
    again = _offsets(phases[:50], std=0.02, time_constant=0.3)
    np.testing.assert_array_equal(again, _offsets(phases[:50], std=0.02, time_constant=0.3))
    assert not np.allclose(again, _offsets(phases[:50], seed=1, std=0.02, time_constant=0.3))


def test_the_offset_fades_as_the_hand_nears_its_grasp():
    phases = [Phase.LEFT_REACH] * 30
    plain = _offsets(phases, std=0.03, fade_distance=0.0)
    distances = iter(np.linspace(0.3, 0.0, 30))
    process = CommandOffsets(CommandPerturbation(std=0.03, fade_distance=0.1), 0, DT)
    faded = []
    for p in phases:
        d = next(distances)
        faded.append(process.next(int(p), lambda arm, d=d: d if arm == "left" else np.inf))
    faded = np.array(faded)
    scale = np.minimum(1.0, np.linspace(0.3, 0.0, 30) / 0.1)
    np.testing.assert_allclose(faded, plain * scale[:, None])
    assert np.all(faded[-1] == 0.0)


def test_bad_perturbations_are_refused_by_name(tmp_path):
    with pytest.raises(ValueError, match="'RETURN_HOME' is not one arm's phase"):
        CommandPerturbation(phases=("RETURN_HOME",))
    with pytest.raises(ValueError, match="std must be >= 0"):
        CommandPerturbation(std=-0.1)
    with pytest.raises(ValueError, match="time_constant must be > 0"):
        CommandPerturbation(time_constant=0.0)
    with pytest.raises(ValueError, match="fade_distance must be >= 0"):
        CommandPerturbation(fade_distance=-1.0)
    with pytest.raises(ValueError, match="max_source_shift must be >= 0 or null"):
        CommandPerturbation(max_source_shift=-0.01)
    store = tmp_path / "never.zarr"
    with pytest.raises(ValueError, match="perturbation.*sigma"):
        collect_demonstrations(store, n_episodes=1, perturbation={"sigma": 0.1},
                               progress=False)
    assert not store.exists()


def test_the_source_shift_is_measured_up_to_the_left_grasp():
    n = 12
    source = np.zeros((n, schema.OBJECT_STATE_DIM))
    source[:, 0] = 0.4 + 0.01 * np.arange(n)  # slides 10 mm a step
    source[:, 7] = 0.3 * np.arange(n)  # the target's moves do not count
    phases = np.full(n, int(Phase.LEFT_REACH))
    phases[5:] = Phase.LEFT_GRASP
    assert source_shift_before_grasp(source, phases) == pytest.approx(0.05)
    never = np.full(n, int(Phase.LEFT_REACH))
    assert source_shift_before_grasp(source, never) == pytest.approx(0.11)


@pytest.mark.slow
def test_a_store_mixes_plain_and_perturbed_demonstrations(tmp_path):
    path = tmp_path / "mixed.zarr"
    env = {"cameras": (), "n_grains": (30, 40)}
    collect_demonstrations(path, n_episodes=1, env_kwargs=env, progress=False)
    assert schema.COMMAND_OFFSET not in ReplayBuffer.open(path)  # a plain store keeps its keys
    settings = {"std": 0.03, "time_constant": 0.5}
    summary = collect_demonstrations(path, n_episodes=2, env_kwargs=env, perturbation=settings,
                                     progress=False)
    assert summary["episodes"] == 2
    rb = ReplayBuffer.open(path)
    state = rb.attrs[ATTRS_KEY]
    assert state["episode_perturbation"] == [
        None, {**settings, "phases": ["LEFT_REACH"], "max_source_shift": 0.005,
               "fade_distance": 0.08}]
    plain, perturbed = rb.get_episode(0), rb.get_episode(1)
    assert np.all(plain[schema.COMMAND_OFFSET] == 0.0)  # the earlier episode sent its actions

    offset = perturbed[schema.COMMAND_OFFSET]
    reach = np.flatnonzero(perturbed[schema.PHASE] == Phase.LEFT_REACH)
    assert np.all(offset[: reach[0]] == 0.0) and np.all(offset[:, RIGHT] == 0.0)
    assert np.abs(offset[reach][:, LEFT]).max() > 0.03
    # The arm followed the disturbed command; the action stored is the expert's own.
    q_next = perturbed[schema.ROBOT_STATE][reach[1:], LEFT]
    sent = schema.commands_sent(perturbed)[reach[:-1], LEFT]
    action = perturbed[schema.ACTION][reach[:-1], LEFT]
    assert np.abs(q_next - sent).mean() < 0.5 * np.abs(q_next - action).mean()
    # A demonstration whose disturbed hand shoved the source is not kept.
    shift = source_shift_before_grasp(perturbed[schema.OBJECT_STATE], perturbed[schema.PHASE])
    assert shift <= 0.005
