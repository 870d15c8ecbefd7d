"""Demonstration collection: a real zarr store in the kuka_pouring schema that
PouringImageDataset accepts, resumable through the Hydra command line."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.pouring_image_dataset import PouringImageDataset
from diffpour.dataset.sim_pouring_dataset import make_sim_pouring_dataset
from diffpour.sim.collect import (
    ATTRS_KEY,
    SIM_VERSION,
    TORQUE_RECORDING_KEY,
    collect_demonstrations,
)

REPO = Path(__file__).resolve().parents[1]
SIZE = (48, 64)
FEW_GRAINS = {"n_grains": (30, 40)}

SHAPE_META = {
    "obs": {
        "camera_0": {"shape": [3, *SIZE], "type": "rgb"},
        "camera_1": {"shape": [3, *SIZE], "type": "rgb"},
        "camera_2": {"shape": [3, *SIZE], "type": "rgb"},
        "robot_state": {"shape": [16], "type": "low_dim"},
        "joint_torque": {"shape": [14], "type": "low_dim"},
    },
    "action": {"shape": [16]},
}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "demos.zarr"
    summary = collect_demonstrations(path, n_episodes=1, n_workers=1, render_size=SIZE,
                                     env_kwargs=FEW_GRAINS, progress=False)
    assert summary["added"] == 1 and summary["episodes"] == 1
    return path


@pytest.mark.slow
def test_store_has_the_dataset_schema(store):
    rb = ReplayBuffer.open(store)
    assert rb.n_episodes == 1
    ep = rb.get_episode(0)
    n = len(ep["action"])
    assert n > 100
    for cam in ("camera_0", "camera_1", "camera_2"):
        assert ep[cam].shape == (n, *SIZE, 3) and ep[cam].dtype == np.uint8
    assert ep["robot_state"].shape == (n, 16) and ep["robot_state"].dtype == np.float32
    assert ep["joint_torque"].shape == (n, 14) and ep["ee_wrench"].shape == (n, 12)
    assert ep["timestamp"].dtype == np.float64 and np.all(np.diff(ep["timestamp"]) > 0)
    assert ep["object_state"].shape == (n, 14)
    total = ep["grains_source"][0]
    assert ep["grains_target"][-1] == total and ep["grains_spilled"][-1] == 0
    # The action of a step is the next step's joint target: the arms follow it.
    np.testing.assert_allclose(ep["robot_state"][1:, :14], ep["action"][:-1, :14], atol=0.03)
    # The first seed that succeeded (which one depends on the CPU: a pour is chaotic in the
    # last bits), every seed before it tried and failed.
    state = rb.attrs[ATTRS_KEY]
    (seed,) = state["episode_seeds"]
    assert state["tried"] == list(range(seed + 1))
    assert sorted(int(s) for s in state["failures"]) == list(range(seed))
    (fill,) = state["episode_fill"]
    assert fill["n_grains"] == total and 0.10 <= fill["fill_mass"] <= 0.30
    assert state["sim_version"] == SIM_VERSION
    assert rb.attrs["source_container_mass"] > 0 and rb.attrs["phase_names"][0] == "RIGHT_REACH"
    assert rb.attrs[TORQUE_RECORDING_KEY] == {"control_hz": 10.0, "interpolate_targets": False,
                                              "torque_lowpass_hz": 20.0,
                                              "torque_noise_std": 0.05}


@pytest.mark.slow
def test_pouring_image_dataset_accepts_the_store(store):
    ds = PouringImageDataset(store, SHAPE_META, horizon=8, n_obs_steps=3, n_action_steps=6)
    sample = ds[len(ds) // 2]
    assert sample["obs"]["camera_0"].shape == (3, 3, *SIZE)
    assert sample["obs"]["joint_torque"].shape == (3, 14)
    assert sample["action"].shape == (8, 16)
    normalizer = ds.get_normalizer()
    assert set(normalizer.keys()) == {*SHAPE_META["obs"], "action"}
    # Every joint target and gripper command moves in a demonstration, so no action
    # dimension is left flat (scale 1): the recorded actions map onto [-1, 1] end to end.
    scaled = normalizer["action"].normalize(ds.get_all_actions())
    ones = torch.ones(16)
    torch.testing.assert_close(scaled.amin(0), -ones, rtol=0, atol=1e-5)
    torch.testing.assert_close(scaled.amax(0), ones, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_cli_continues_an_existing_store_in_parallel(store):
    cmd = [
        sys.executable, "-m", "diffpour.sim.collect", "n_episodes=2", f"output={store}",
        "n_workers=2", f"render_size=[{SIZE[0]},{SIZE[1]}]", "env.n_grains=[30,40]",
    ]
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "2 demonstrations" in out.stdout
    rb = ReplayBuffer.open(store)
    assert rb.n_episodes == 2
    state = rb.attrs[ATTRS_KEY]
    seeds = state["episode_seeds"]
    assert len(set(seeds)) == 2 and len(state["episode_fill"]) == 2
    assert seeds[0] == min(s for s in state["tried"] if str(s) not in state["failures"])
    # Already complete: nothing more is collected.
    again = collect_demonstrations(store, n_episodes=2, progress=False)
    assert again["added"] == 0 and again["episodes"] == 2


@pytest.mark.slow
def test_task_dataset_uses_an_existing_store_without_collecting(store):
    before = ReplayBuffer.open(store).n_episodes
    ds = make_sim_pouring_dataset(store, SHAPE_META, n_demonstrations=1, horizon=8,
                                  n_obs_steps=3, n_action_steps=6)
    assert ReplayBuffer.open(store).n_episodes == before
    assert len(ds) > 0 and ds[0]["action"].shape == (8, 16)


@pytest.mark.slow
def test_collection_refuses_to_mix_simulator_versions(store, tmp_path):
    import shutil

    old = tmp_path / "old.zarr"
    shutil.copytree(store, old)
    rb = ReplayBuffer.open(old, mode="a")
    rb.attrs[ATTRS_KEY] = {**rb.attrs[ATTRS_KEY], "sim_version": SIM_VERSION - 1}
    before = rb.n_episodes
    with pytest.raises(ValueError, match=f"simulator version {SIM_VERSION - 1}"):
        collect_demonstrations(old, n_episodes=before + 1, render_size=SIZE, progress=False)
    assert ReplayBuffer.open(old).n_episodes == before


def test_a_complete_store_of_another_simulator_version_is_refused_unchanged(tmp_path):
    from diffpour.dataset.synthetic import write_synthetic_pouring_dataset

    path = write_synthetic_pouring_dataset(tmp_path / "old.zarr", n_episodes=2,
                                           episode_length=12, image_shape=(24, 32))
    rb = ReplayBuffer.open(path, mode="a")
    old = {"sim_version": SIM_VERSION - 1, "tried": [0, 1], "episode_seeds": [0, 1],
           "episode_fill": [{}, {}], "failures": {}}
    rb.attrs[ATTRS_KEY] = old
    # nothing is missing, yet training on it would mean evaluating in a simulator it does
    # not match
    with pytest.raises(ValueError, match=f"2 demonstrations of simulator version "
                                         f"{SIM_VERSION - 1}, this is version {SIM_VERSION}"):
        collect_demonstrations(path, n_episodes=2, render_size=(24, 32), progress=False)
    assert ReplayBuffer.open(path).n_episodes == 2
    assert ReplayBuffer.open(path).attrs[ATTRS_KEY] == old


def test_collection_refuses_to_append_to_a_store_it_did_not_collect(tmp_path):
    from diffpour.dataset.synthetic import write_synthetic_pouring_dataset

    recorded = write_synthetic_pouring_dataset(tmp_path / "recorded.zarr", n_episodes=2,
                                               episode_length=12, image_shape=(24, 32))
    with pytest.raises(ValueError, match="did not collect"):
        collect_demonstrations(recorded, n_episodes=3, render_size=(24, 32), progress=False)
    assert ReplayBuffer.open(recorded).n_episodes == 2  # nothing was added


def test_collection_refuses_to_mix_torque_recordings(tmp_path):
    from diffpour.dataset.synthetic import write_synthetic_pouring_dataset

    path = write_synthetic_pouring_dataset(tmp_path / "ramped.zarr", n_episodes=2,
                                           episode_length=12, image_shape=(24, 32))
    rb = ReplayBuffer.open(path, mode="a")
    rb.attrs[ATTRS_KEY] = {"sim_version": SIM_VERSION, "tried": [0, 1],
                           "episode_seeds": [0, 1], "episode_fill": [{}, {}], "failures": {}}
    ramped = {"control_hz": 10.0, "interpolate_targets": True, "torque_lowpass_hz": 20.0,
              "torque_noise_std": 0.05}
    rb.attrs[TORQUE_RECORDING_KEY] = ramped
    # held targets (the default) would make a store the servo replay cannot read in one way
    with pytest.raises(ValueError, match="interpolate_targets': True"):
        collect_demonstrations(path, n_episodes=3, render_size=(24, 32), progress=False)
    assert ReplayBuffer.open(path).n_episodes == 2
    assert ReplayBuffer.open(path).attrs[TORQUE_RECORDING_KEY] == ramped


@pytest.mark.slow
def test_frames_are_rendered_for_camera_policies_and_for_stores_that_hold_them(store, tmp_path):
    from diffpour.dataset.sim_pouring_dataset import _needs_frames

    fresh = tmp_path / "fresh.zarr"
    assert not _needs_frames(fresh, [])  # a camera-free policy's new store: no frames
    assert _needs_frames(fresh, [[3, *SIZE]])
    assert _needs_frames(store, [])  # topping up a store with frames keeps its keys


PERTURBED = {"n_demonstrations": 1, "seed_offset": 100,
             "settings": {"std": 0.03, "time_constant": 0.5}}


def test_task_dataset_refuses_more_perturbed_demonstrations_than_demonstrations(tmp_path):
    path = tmp_path / "demos.zarr"
    with pytest.raises(ValueError, match=r"perturbed.n_demonstrations must be between 1 and "
                                         r"task.dataset.n_demonstrations \(2\), found 3"):
        make_sim_pouring_dataset(path, SHAPE_META, n_demonstrations=2,
                                 perturbed={**PERTURBED, "n_demonstrations": 3})
    assert not path.exists()  # refused before anything was collected


POUR_PERTURBED = {"n_demonstrations": 1, "seed_offset": 300,
                  "settings": {"std": 0.01, "time_constant": 0.5,
                               "phases": ["APPROACH", "POUR", "WAIT", "UPRIGHT"]}}


def test_task_dataset_checks_each_group_of_perturbed_demonstrations(tmp_path):
    from diffpour.dataset.synthetic import write_synthetic_pouring_dataset
    from diffpour.sim.collect import perturbation_settings

    path = write_synthetic_pouring_dataset(tmp_path / "mixed.zarr", n_episodes=3,
                                           episode_length=12, image_shape=(24, 32))
    rb = ReplayBuffer.open(path, mode="a")
    reach, pour = (perturbation_settings(g["settings"]) for g in (PERTURBED, POUR_PERTURBED))
    rb.attrs[ATTRS_KEY] = {"sim_version": SIM_VERSION, "tried": [0, 100, 300],
                           "episode_seeds": [0, 100, 300], "episode_fill": [{}, {}, {}],
                           "failures": {}, "episode_perturbation": [None, reach, pour]}
    ask = dict(n_demonstrations=3, collect_workers=1, horizon=8, n_obs_steps=3,
               n_action_steps=6)
    dataset = make_sim_pouring_dataset(path, SHAPE_META, perturbed=[PERTURBED, POUR_PERTURBED],
                                       **ask)
    assert dataset.replay_buffer.n_episodes == 3  # complete: nothing collected
    # Both groups asked as reach perturbations: the store's pour group is named.
    with pytest.raises(ValueError, match=r"holds 2 perturbed demonstrations \(settings "
                                         r"\{'std': 0.01.*'POUR'.*asks for 1 with \{'std': 0.03"):
        make_sim_pouring_dataset(path, SHAPE_META,
                                 perturbed=[PERTURBED, {**PERTURBED, "seed_offset": 300}], **ask)
    with pytest.raises(ValueError, match=r"found 4 over all groups"):
        make_sim_pouring_dataset(path, SHAPE_META, perturbed=[
            PERTURBED, {**POUR_PERTURBED, "n_demonstrations": 3}], **ask)
    assert ReplayBuffer.open(path).n_episodes == 3


@pytest.mark.slow
def test_task_dataset_tops_up_with_perturbed_demonstrations_and_checks_them(store, tmp_path):
    import shutil

    mixed = tmp_path / "mixed.zarr"
    shutil.copytree(store, mixed)
    n_plain = ReplayBuffer.open(mixed).n_episodes
    # A plain store that already has the episodes but not the perturbed ones is refused.
    with pytest.raises(ValueError, match=r"holds 0 perturbed demonstrations; the config asks "
                                         r"for 1 with \{'std': 0.03"):
        make_sim_pouring_dataset(mixed, SHAPE_META, n_demonstrations=n_plain,
                                 perturbed=PERTURBED, horizon=8, n_obs_steps=3, n_action_steps=6)
    assert ReplayBuffer.open(mixed).n_episodes == n_plain

    make_sim_pouring_dataset(mixed, SHAPE_META, n_demonstrations=n_plain + 1,
                             perturbed=PERTURBED, collect_workers=1, horizon=8, n_obs_steps=3,
                             n_action_steps=6)
    state = ReplayBuffer.open(mixed).attrs[ATTRS_KEY]
    assert ReplayBuffer.open(mixed).n_episodes == n_plain + 1
    assert state["episode_perturbation"][:n_plain] == [None] * n_plain
    assert state["episode_perturbation"][-1]["std"] == 0.03
    assert state["episode_seeds"][-1] >= 100

    # Asked for other settings, the same store is refused, and nothing is added to it.
    other = {**PERTURBED, "settings": {"std": 0.02, "time_constant": 0.5}}
    with pytest.raises(ValueError, match=r"holds 1 perturbed demonstrations \(settings "
                                         r"\{'std': 0.03.*asks for 1 with \{'std': 0.02"):
        make_sim_pouring_dataset(mixed, SHAPE_META, n_demonstrations=n_plain + 1,
                                 perturbed=other, horizon=8, n_obs_steps=3, n_action_steps=6)
    assert ReplayBuffer.open(mixed).n_episodes == n_plain + 1
