"""A tiny real policy to serve in the tests, observations of its synthetic store, and
helpers of the serving tests."""

import time
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.pouring_image_dataset import PouringImageDataset
from diffpour.dataset.synthetic import write_synthetic_pouring_dataset
from diffpour.policy.loading import build_policy
from diffpour.real_world.serving.policy_client import PolicyClient

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")
IMAGE_HW = (24, 32)
CAMERAS = ("camera_0", "camera_1", "camera_2")


def tiny_served_policy(root: Path):
    """(policy, shape_meta, replay buffer) of a tiny 3-camera + torque policy."""
    store = write_synthetic_pouring_dataset(
        root / "demo.zarr", n_episodes=2, episode_length=16, image_shape=IMAGE_HW, seed=1,
    )
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(
            "train_diffusion_unet_hybrid",
            overrides=[
                "task=kuka_pouring", "+experiment=tiny", "obs=multi_view_torque",
                f"task.dataset_path={store}",
                f"task.image_shape=[3,{IMAGE_HW[0]},{IMAGE_HW[1]}]", "crop_shape=[20,28]",
                "task.dataset.val_ratio=0.0", "policy.num_inference_steps=4",
            ],
        )
    torch.manual_seed(0)
    policy = build_policy(cfg)
    dataset = PouringImageDataset(
        store, cfg.shape_meta, horizon=cfg.horizon, n_obs_steps=cfg.n_obs_steps,
        n_action_steps=cfg.n_action_steps,
    )
    policy.set_normalizer(dataset.get_normalizer())
    policy.eval()
    shape_meta = OmegaConf.to_container(cfg.shape_meta, resolve=True)
    return policy, shape_meta, ReplayBuffer.open(store)


def step_obs(rb, t: int) -> dict[str, np.ndarray]:
    """Observation of step t as the robot side sends it (camera frames (H, W, 3) uint8)."""
    obs = {key: np.asarray(rb[key][t]) for key in (*CAMERAS, "robot_state", "joint_torque")}
    obs["timestamp"] = np.float64(rb["timestamp"][t])
    return obs


def episode(address, rb, start: int, steps: int = 6, secret=None) -> list[np.ndarray]:
    """The action chunks of one episode on a new connection: reset, then ``steps``
    observations from step ``start`` (on a server with a ``seed``, the same every time)."""
    with PolicyClient(*address, timeout=30.0, secret=secret) as client:
        client.reset()
        return [client.act(step_obs(rb, start + t))[0] for t in range(steps)]


def wait_for(condition, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out waiting"
        time.sleep(0.01)
