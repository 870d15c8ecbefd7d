"""One observation for the policy: the training windows, the simulated rollouts and the policy
server give it the same tensors for the same raw steps, bit for bit."""

import numpy as np
import pytest
import torch

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.derived_obs import derived_observation
from diffpour.dataset.pouring_image_dataset import PouringImageDataset
from diffpour.env_runner import sim_pouring_runner
from diffpour.env_runner.env_workers import ChunkResult
from diffpour.env_runner.sim_pouring_runner import SimPouringRunner
from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.policy_client import PolicyClient
from diffpour.real_world.serving.server import PolicyServer

N_OBS, N_ACTION, HORIZON = 3, 4, 8
SEED_START = 500  # trial k of the rollouts replays episode k
RAW_KEYS = ("camera_0", "camera_1", "camera_2", "robot_state", "joint_torque")
CAMERA = {"type": "rgb"}
# (shape_meta obs, torque representation): every camera with the raw torque; the residual
# torque and the derived hand pose; frames resized from the store's size (the server takes
# frames at the policy's size only).
VARIANTS = {
    "multi_view_torque": ({"camera_0": [3, 48, 64], "camera_1": [3, 48, 64],
                           "camera_2": [3, 48, 64], "robot_state": [16], "joint_torque": [14]},
                          "raw"),
    "residual_ee_pose": ({"camera_1": [3, 48, 64], "robot_state": [16], "joint_torque": [14],
                          "ee_pose": [18]}, "residual"),
    "single_view_resized": ({"camera_0": [3, 24, 32], "robot_state": [16]}, "raw"),
}
SERVED = ("multi_view_torque", "residual_ee_pose")


def shape_meta_of(variant: str) -> dict:
    obs, _ = VARIANTS[variant]
    return {
        "obs": {key: {"shape": shape, **(CAMERA if len(shape) == 3 else {"type": "low_dim"})}
                for key, shape in obs.items()},
        "action": {"shape": [16]},
    }


@pytest.fixture(scope="module")
def store(synthetic_store):
    return synthetic_store(seed=11, n_episodes=2, episode_length=24)


def raw_step(rb, index: int) -> dict[str, np.ndarray]:
    """Step ``index`` of the store as the simulator or the robot gives it."""
    return {key: np.asarray(rb[key][index]) for key in RAW_KEYS}


class RecordingPolicy:
    """Keeps every observation batch it is given; holds the current joint targets."""

    device = torch.device("cpu")
    n_obs_steps = N_OBS
    n_action_steps = N_ACTION

    def __init__(self):
        self.batches: list[dict[str, torch.Tensor]] = []

    def eval(self):
        return self

    def parameters(self):
        return iter(())

    def predict_action(self, obs_dict, generator=None, num_inference_steps=None):
        self.batches.append({key: value.clone() for key, value in obs_dict.items()})
        state = obs_dict["robot_state"][:, -1]
        action = state[:, None].repeat(1, N_ACTION, 1)
        return {"action": action, "action_pred": action}


class ReplayPool:
    """Stands in for the simulator's worker pool: trial k replays episode k of the store."""

    rb = None

    def __init__(self, make_env, n_workers, video_keys=()):
        self.n_workers = n_workers
        self.position: dict[int, tuple[int, int]] = {}  # worker -> (next index, episode end)

    def __len__(self):
        return self.n_workers

    def _episode(self, seed: int) -> tuple[int, int]:
        ends = self.rb.episode_ends
        episode = seed - SEED_START
        return (0 if episode == 0 else int(ends[episode - 1])), int(ends[episode])

    def reset(self, seeds):
        first = {}
        for worker, seed in seeds.items():
            start, end = self._episode(seed)
            self.position[worker] = (start + 1, end)
            first[worker] = raw_step(self.rb, start)
        return first

    def execute(self, chunks, record):
        reports = {}
        for worker, chunk in chunks.items():
            step, end = self.position[worker]
            stop = min(step + len(chunk), end)
            observations = [raw_step(self.rb, i) for i in range(step, stop)]
            self.position[worker] = (stop, end)
            reports[worker] = ChunkResult(observations, [{}] * len(observations), stop >= end)
        return reports

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass


def dataset_windows(store, variant: str) -> tuple[PouringImageDataset, dict[int, int]]:
    """The training dataset and, per store index, the sample whose current step it is."""
    _, torque = VARIANTS[variant]
    dataset = PouringImageDataset(store, shape_meta_of(variant), horizon=HORIZON,
                                  n_obs_steps=N_OBS, n_action_steps=N_ACTION,
                                  torque_representation=torque)
    current = {}
    for idx in range(len(dataset)):
        current.setdefault(int(dataset.sampler.window_steps(idx, N_OBS)[-1]), idx)
    return dataset, current


def assert_same_input(batch: dict[str, torch.Tensor], row: int, sample: dict, where: str):
    assert sorted(batch) == sorted(sample), where
    for key, expected in sample.items():
        got = batch[key][row]
        assert got.dtype == expected.dtype and got.shape == expected.shape, (where, key)
        assert torch.equal(got, expected), f"{where}: '{key}' differs from the training window"


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_rollouts_give_the_policy_the_training_windows(store, variant, tmp_path, monkeypatch):
    rb = ReplayBuffer.open(store)
    dataset, current = dataset_windows(store, variant)
    monkeypatch.setattr(ReplayPool, "rb", rb)
    monkeypatch.setattr(sim_pouring_runner, "EnvWorkerPool", ReplayPool)
    _, torque = VARIANTS[variant]
    runner = SimPouringRunner(tmp_path, shape_meta_of(variant), n_obs_steps=N_OBS,
                              n_action_steps=N_ACTION, n_trials=2, seed_start=SEED_START,
                              max_steps=17, n_workers=2, n_videos=0, frame_codec="none",
                              torque_representation=torque, show_progress=False)
    policy = RecordingPolicy()
    runner.run(policy)
    # Both trials step together: one batch per chunk, row k is trial k (episode k).
    assert len(policy.batches) == 5
    for call, batch in enumerate(policy.batches):
        for row in range(2):
            start = 0 if row == 0 else int(rb.episode_ends[row - 1])
            index = start + call * N_ACTION
            sample = dataset[current[index]]["obs"]
            assert_same_input(batch, row, sample, f"rollout step {call * N_ACTION}, trial {row}")


def client_step(rb, index: int, variant: str) -> dict[str, np.ndarray]:
    step = raw_step(rb, index)
    if "ee_pose" in VARIANTS[variant][0]:  # the robot's controller reports the hand pose
        step["ee_pose"] = derived_observation("ee_pose", step["robot_state"])
    return step


@pytest.mark.parametrize("variant", SERVED)
def test_the_server_gives_the_policy_the_training_windows(store, variant):
    rb = ReplayBuffer.open(store)
    dataset, current = dataset_windows(store, variant)
    policy = RecordingPolicy()
    _, torque = VARIANTS[variant]
    start = int(rb.episode_ends[0])  # the second episode, from its first step
    with PolicyServer(policy, shape_meta_of(variant), ServerConfig(port=0),
                      torque_representation=torque) as server:
        with PolicyClient(*server.address, timeout=30.0) as client:
            client.reset()
            for t in range(6):
                client.act(client_step(rb, start + t, variant))
            # A whole history at once replaces the session's, padded the same way.
            client.act({key: np.stack([client_step(rb, start + t, variant)[key]
                                       for t in range(2)]) for key in client_step(rb, 0, variant)})
    steps = [*range(6), 1]
    assert len(policy.batches) == len(steps)
    for t, batch in zip(steps, policy.batches, strict=True):
        assert_same_input(batch, 0, dataset[current[start + t]]["obs"], f"server step {t}")
