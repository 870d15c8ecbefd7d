"""pour_progress: each arm's held mass and the poured fraction as an observation, computed
episode by episode and the same in the dataset, the simulated rollouts and the policy server
(on the first steps of a real simulated demonstration)."""

import numpy as np
import pytest
import torch
from helpers import TRAIN_CONFIG, RecordingPolicy, compose_config

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset import progress_cache
from diffpour.dataset.obs_adapter import ObservationAdapter
from diffpour.dataset.pouring_image_dataset import PouringImageDataset
from diffpour.dataset.progress_obs import (
    PREVIOUS_ACTION,
    PROGRESS_KEY,
    progress_settings,
    recorded_settings,
    simulator_settings,
)
from diffpour.dataset.shape_meta import shape_problems
from diffpour.env_runner.sim_pouring_runner import SimPouringRunner
from diffpour.force.progress import ProgressConfig, pour_progress
from diffpour.policy.loading import build_policy
from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.policy_client import PolicyClient, PolicyServerError
from diffpour.real_world.serving.server import PolicyServer
from diffpour.sim.collect import episode_arrays, recording_attrs

ENV_KWARGS = {"cameras": (), "n_grains": (30, 40)}
SEED = 0
N_STEPS = 165  # the right arm holds the target from about step 70, the left the source from 150
LATER = 100  # an episode started here: the right arm holds, the left does not yet
N_OBS = N_ACTION = 3  # each step is in exactly one policy call's history
META = {"obs": {"robot_state": {"shape": [16]}, "joint_torque": {"shape": [14]},
                PROGRESS_KEY: {"shape": [3]}},
        "action": {"shape": [16]}}


def offline(episode: dict, cfg: ProgressConfig) -> np.ndarray:
    """pour_progress over a whole episode, as (T, 3) float32 observations."""
    estimate = pour_progress(episode, cfg)
    return np.column_stack([estimate.held_mass, estimate.poured_fraction]).astype(np.float32)


def first_steps(episode: dict, start: int, stop: int | None = None) -> dict:
    return {key: values[start:stop] for key, values in episode.items()}


@pytest.fixture(scope="module")
def demo():
    """The first N_STEPS of the scripted expert's demonstration, and pour_progress over them."""
    from diffpour.sim.expert import run_expert_episode
    from diffpour.sim.pouring_env import PouringEnv

    env = PouringEnv(**ENV_KWARGS)
    _, _, steps = run_expert_episode(env, seed=SEED, max_steps=N_STEPS)
    env.close()
    episode = episode_arrays(steps, cameras=())
    values = offline(episode, ProgressConfig())
    # Both arms hold a container by the end: the values are not all zero.
    assert values[-1, 0] > 0.2 and values[-1, 1] > 0.05
    return episode, values


# ---------------------------------------------------------------------------- dataset
@pytest.mark.slow
def test_the_dataset_computes_it_episode_by_episode_and_keeps_it(demo, tmp_path, monkeypatch):
    episode, values = demo
    later = first_steps(episode, LATER)
    path = tmp_path / "demos.zarr"
    buffer = ReplayBuffer.create(path)
    for ep in (episode, later):
        buffer.add_episode(ep)
    for key, value in recording_attrs(ENV_KWARGS).items():
        buffer.attrs[key] = value
    cache = tmp_path / "cache"

    def load():
        return PouringImageDataset(path, META, horizon=1, n_obs_steps=1, n_action_steps=1,
                                   progress_cache_dir=cache)

    dataset = load()
    assert dataset.obs_adapter.progress == ProgressConfig().to_dict()  # what the store records
    # The second episode starts a tracker of its own: not the first one's values from LATER.
    expected = np.concatenate([values, offline(later, ProgressConfig())])
    assert not np.array_equal(expected[len(values):], values[LATER:])
    seen = np.stack([dataset[i]["obs"][PROGRESS_KEY][-1].numpy() for i in range(len(dataset))])
    steps = [int(dataset.sampler.window_steps(i, 1)[-1]) for i in range(len(dataset))]
    np.testing.assert_array_equal(seen, expected[steps])
    assert sorted(steps) == list(range(len(expected)))
    assert PROGRESS_KEY in dataset.get_normalizer()
    # Loaded again, every episode's values come from the cache.
    assert len(list(cache.glob("*.npy"))) == 2

    def no_tracker(*args, **kwargs):
        raise AssertionError("the tracker ran again")

    monkeypatch.setattr(progress_cache, "episode_progress", no_tracker)
    np.testing.assert_array_equal(load()[len(dataset) - 1]["obs"][PROGRESS_KEY][-1],
                                  expected[steps[-1]])


@pytest.mark.slow
def test_worker_processes_compute_the_same_values_and_keep_each(demo, tmp_path):
    episode, values = demo
    later = first_steps(episode, LATER)
    arrays = {key: np.concatenate([episode[key], later[key]])
              for key in progress_cache.EPISODE_KEYS}
    ends = np.array([len(values), len(values) + len(values) - LATER])
    here = progress_cache.store_progress(arrays, ends, ProgressConfig())
    cache = tmp_path / "cache"
    pooled = progress_cache.store_progress(arrays, ends, ProgressConfig(), cache_dir=cache,
                                           n_workers=2)
    np.testing.assert_array_equal(pooled, here)
    np.testing.assert_array_equal(here[: len(values)], values)
    assert len(list(cache.glob("*.npy"))) == 2
    with pytest.raises(ValueError, match="n_workers must be >= 1, found 0"):
        progress_cache.store_progress(arrays, ends, ProgressConfig(), n_workers=0)


def test_the_settings_follow_what_the_store_records_and_a_contradiction_is_named(tmp_path):
    rng = np.random.default_rng(0)
    steps = {"robot_state": rng.uniform(-1, 1, (6, 16)).astype(np.float32),
             "joint_torque": rng.uniform(-1, 1, (6, 14)).astype(np.float32),
             "action": rng.uniform(-1, 1, (6, 16)).astype(np.float32)}
    path = tmp_path / "ramped.zarr"
    buffer = ReplayBuffer.create(path)
    buffer.add_episode(steps)
    ramped = {**ENV_KWARGS, "interpolate_targets": True, "torque_lowpass_hz": None}
    for key, value in recording_attrs(ramped).items():
        buffer.attrs[key] = value
    buffer.attrs["source_container_mass"] = 0.2
    kwargs = {"horizon": 1, "n_obs_steps": 1, "n_action_steps": 1}
    dataset = PouringImageDataset(path, META, progress={"window": 4}, **kwargs)
    settings = dataset.obs_adapter.progress
    assert (settings["interpolate_targets"], settings["lowpass_hz"], settings["window"],
            settings["source_container_mass"]) == (True, None, 4, 0.2)
    cfg = ProgressConfig.from_mapping(settings)
    np.testing.assert_array_equal(dataset[5]["obs"][PROGRESS_KEY][-1], offline(steps, cfg)[5])
    with pytest.raises(ValueError, match=r"interpolate_targets=False where dataset .*ramped.zarr "
                                         r"records True"):
        PouringImageDataset(path, META, progress={"interpolate_targets": False}, **kwargs)
    # The rollouts' simulator records what a store it collected would.
    assert simulator_settings(ramped) == {**recorded_settings(buffer.attrs),
                                          "source_container_mass": 0.12}  # the scene's
    # A store without recorded settings takes the defaults, and the configured ones.
    assert recorded_settings({}) == {}
    assert progress_settings({"lowpass_hz": None}, {}, "a store")["lowpass_hz"] is None


def test_a_store_needs_the_joints_and_torques_it_is_computed_from():
    specs = ObservationAdapter(META, 1).specs
    store = {"action": np.zeros((3, 16), np.float32), "robot_state": np.zeros((3, 16))}
    assert shape_problems(store, specs, (16,)) == [
        "missing key 'data/joint_torque' (low_dim, expected shape [14])",
        "'pour_progress' is computed from 'data/joint_torque', which the store lacks"]


# ---------------------------------------------------------------------------- the adapter
def test_the_adapter_keeps_its_settings_and_refuses_a_step_without_its_episode():
    adapter = ObservationAdapter(META, N_OBS, progress={"window": 4})
    assert adapter.to_dict()["progress"] == ProgressConfig(window=4).to_dict()
    assert ObservationAdapter.from_dict(adapter.to_dict()) == adapter
    assert [(s.key, s.shape) for s in adapter.raw_specs()] == [
        ("joint_torque", (14,)), ("robot_state", (16,)), (PREVIOUS_ACTION, (16,))]
    gravity = ObservationAdapter(META, N_OBS, progress={"load": "gravity"})
    assert PREVIOUS_ACTION not in [s.key for s in gravity.raw_specs()]
    # Without pour_progress in the observations no settings are kept.
    plain = {"obs": {"robot_state": {"shape": [16]}}, "action": {"shape": [16]}}
    assert ObservationAdapter(plain, N_OBS, progress={"window": 4}).progress is None
    step = {"robot_state": np.zeros(16, np.float32), "joint_torque": np.zeros(14, np.float32)}
    with pytest.raises(ValueError, match="depends on the episode's steps before"):
        adapter.observe(step)
    with pytest.raises(ValueError, match=r"the step lacks \['previous_action'\]"):
        adapter.new_episode().observe(step)
    with pytest.raises(ValueError, match=r"unknown progress config keys \['windw'\]"):
        ObservationAdapter(META, N_OBS, progress={"windw": 4})
    wrong = {"obs": {PROGRESS_KEY: {"shape": [2]}}, "action": {"shape": [16]}}
    with pytest.raises(ValueError, match=r"pour_progress has shape \[3\] .* asks for \[2\]"):
        ObservationAdapter(wrong, N_OBS)


@pytest.mark.parametrize("task", ["sim_pouring", "kuka_pouring"])
def test_the_obs_variant_is_multi_view_torque_and_pour_progress(task):
    cfg = compose_config(TRAIN_CONFIG, f"task={task}", "+experiment=sim_image",
                         "obs=multi_view_torque_progress", "obs.progress={window: 4}")
    torque = compose_config(TRAIN_CONFIG, f"task={task}", "obs=multi_view_torque")
    assert list(cfg.shape_meta.obs) == [*torque.shape_meta.obs, PROGRESS_KEY]
    assert list(cfg.shape_meta.obs[PROGRESS_KEY].shape) == [3]
    # The settings reach the dataset, the rollouts and the adapter a checkpoint falls back on.
    assert cfg.task.dataset.progress == {"window": 4}
    if task == "sim_pouring":
        assert cfg.task.env_runner.progress == cfg.task.eval_runner.progress == {"window": 4}
    assert ObservationAdapter.from_config(cfg).progress_config == ProgressConfig(window=4)
    assert build_policy(cfg).obs_shapes[PROGRESS_KEY] == (3,)
    assert compose_config(TRAIN_CONFIG, f"task={task}").task.dataset.progress is None


def test_the_low_dim_variant_is_low_dim_ee_and_pour_progress():
    cfg = compose_config(TRAIN_CONFIG, "+experiment=sim_low_dim", "obs=low_dim_ee_progress")
    low_dim = compose_config(TRAIN_CONFIG, "+experiment=sim_low_dim", "obs=low_dim_ee")
    assert list(cfg.shape_meta.obs) == [*low_dim.shape_meta.obs, PROGRESS_KEY]
    assert cfg.task.dataset.progress is None and cfg.task.env_runner.progress is None
    # The recipe's training-time noise stays on the inputs it names, none on the progress.
    assert PROGRESS_KEY not in cfg.policy.obs_noise
    assert build_policy(cfg).obs_shapes[PROGRESS_KEY] == (3,)


# ---------------------------------------------------------------------------- rollouts
class ExpertReplay(RecordingPolicy):
    """Executes the recorded expert's actions, chunk by chunk, and keeps what it observes."""

    def __init__(self, actions: np.ndarray, adapter: ObservationAdapter):
        super().__init__(N_OBS, N_ACTION)
        self.actions = actions
        self.obs_adapter = adapter
        self.chunks: list[np.ndarray] = []

    def respond(self, obs_dict):
        start = min(len(self.chunks) * N_ACTION, len(self.actions) - N_ACTION)
        self.chunks.append(self.actions[start:start + N_ACTION])
        return torch.from_numpy(self.chunks[-1])[None]


def observed_steps(batches: list[dict[str, torch.Tensor]]) -> dict[str, np.ndarray]:
    """Every step the policy saw, in order: the first call's step, then each call's new ones."""
    steps = [{key: value[0, -1:] for key, value in batches[0].items()}]
    steps += [{key: value[0, -N_ACTION:] for key, value in batch.items()}
              for batch in batches[1:]]
    return {key: torch.cat([s[key] for s in steps]).numpy() for key in batches[0]}


@pytest.mark.slow
def test_the_rollouts_follow_each_step_with_the_action_executed_before_it(demo, tmp_path):
    episode, _ = demo
    runner = SimPouringRunner(tmp_path, META, n_obs_steps=N_OBS, n_action_steps=N_ACTION,
                              n_trials=1, seed_start=SEED, max_steps=N_STEPS, n_workers=1,
                              n_videos=0, frame_codec="none", env_kwargs=ENV_KWARGS,
                              show_progress=False)
    policy = ExpertReplay(episode["action"], ObservationAdapter(META, N_OBS))
    runner.run(policy)
    seen = observed_steps(policy.batches)
    n = len(seen["robot_state"])
    assert n > N_STEPS - 2 * N_ACTION
    executed = np.concatenate(policy.chunks)[:n]
    expected = offline({"robot_state": seen["robot_state"], "joint_torque": seen["joint_torque"],
                        "action": executed}, policy.obs_adapter.progress_config)
    np.testing.assert_array_equal(seen[PROGRESS_KEY], expected)
    assert expected[:, 0].max() > 0.2 and expected[:, 1].max() > 0.05  # both arms held


def test_the_rollouts_refuse_a_policy_whose_torque_was_recorded_otherwise(tmp_path):
    runner = SimPouringRunner(tmp_path, META, n_obs_steps=N_OBS, n_action_steps=N_ACTION,
                              env_kwargs={"interpolate_targets": True})
    assert runner.obs_adapter.progress["interpolate_targets"] is True  # its own: the simulator's
    policy = ExpertReplay(np.zeros((N_ACTION, 16), np.float32), ObservationAdapter(META, N_OBS))
    with pytest.raises(ValueError, match=r"interpolate_targets=False where this runner's "
                                         r"simulator \(env_kwargs\) records True"):
        runner._policy_adapter(policy)


# ---------------------------------------------------------------------------- the server
class ProgressProbe(ExpertReplay):
    """Answers each request with the newest step's pour_progress in its action's first
    columns, so that the client reads what the server computed."""

    def __init__(self, adapter: ObservationAdapter):
        super().__init__(np.zeros((N_ACTION, 16), np.float32), adapter)

    def respond(self, obs_dict):
        action = torch.zeros(1, N_ACTION, 16)
        action[:, :, :3] = obs_dict[PROGRESS_KEY][:, -1:]
        return action


def wire_step(episode: dict, t: int, start: int = 0) -> dict[str, np.ndarray]:
    """Step t as a robot sends it: with the action commanded before it (any at the start)."""
    return {"robot_state": episode["robot_state"][t], "joint_torque": episode["joint_torque"][t],
            PREVIOUS_ACTION: episode["action"][max(t - 1, start)],
            "timestamp": episode["timestamp"][t]}


def served_values(client, episode, steps) -> np.ndarray:
    return np.stack([client.act(wire_step(episode, t, steps[0]))[0][0, :3] for t in steps])


@pytest.mark.slow
def test_a_served_session_follows_its_episode_and_a_new_one_starts_afresh(demo):
    episode, values = demo
    policy = ProgressProbe(ObservationAdapter(META, N_OBS))
    with PolicyServer(policy, META, ServerConfig(port=0)) as server:
        with PolicyClient(*server.address, timeout=30.0) as client:
            assert client.hello()["obs_format"][PREVIOUS_ACTION]["shape"] == [16]
            client.reset()
            # The episode's start as one history, then a step per request.
            start = [wire_step(episode, t) for t in range(5)]
            first, _ = client.act({key: np.stack([s[key] for s in start]) for key in start[0]})
            np.testing.assert_array_equal(first[0, :3], values[4])
            np.testing.assert_array_equal(served_values(client, episode, range(5, N_STEPS)),
                                          values[5:])
            with pytest.raises(PolicyServerError, match="a history can only start an episode"):
                client.act({key: np.stack([s[key] for s in start]) for key in start[0]})
            # reset: a new episode, a new tracker.
            client.reset()
            again = served_values(client, episode, range(LATER, LATER + 5))
        with PolicyClient(*server.address, timeout=30.0) as other:  # a new session
            fresh = served_values(other, episode, range(LATER, LATER + 5))
    expected = offline(first_steps(episode, LATER, LATER + 5), policy.obs_adapter.progress_config)
    np.testing.assert_array_equal(again, expected)
    np.testing.assert_array_equal(fresh, expected)
    assert not np.array_equal(fresh, values[LATER:LATER + 5])
