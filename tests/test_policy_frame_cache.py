"""policy.cache_frames: every camera frame is encoded once while it stays in the history,
with the actions of encoding all n_obs_steps frames at every call."""

import pytest
import torch
from diffusers import DDIMScheduler
from helpers import TRAIN_CONFIG, compose_config
from torch import nn

from diffpour.model.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer
from diffpour.model.vision.multi_image_obs_encoder import MultiImageObsEncoder
from diffpour.model.vision.spatial_softmax import SpatialSoftmax
from diffpour.policy.diffusion_unet_hybrid_image_policy import DiffusionUnetHybridImagePolicy
from diffpour.policy.loading import build_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")
CAMERAS = ("camera_0", "camera_1")
META = {
    "obs": {**{cam: {"shape": [3, 24, 32], "type": "rgb"} for cam in CAMERAS},
            "robot_state": {"shape": [16], "type": "low_dim"}},
    "action": {"shape": [16]},
}
N_OBS = 3


def _policy(cache_frames: bool) -> DiffusionUnetHybridImagePolicy:
    torch.manual_seed(0)  # the same weights for every call
    rgb = nn.Sequential(nn.Conv2d(3, 8, 5, stride=2), nn.GroupNorm(2, 8), nn.ReLU(),
                        SpatialSoftmax(8, num_keypoints=4))
    encoder = MultiImageObsEncoder(META, rgb, crop_shape=(20, 28))
    policy = DiffusionUnetHybridImagePolicy(
        META, DDIMScheduler(num_train_timesteps=20), encoder, horizon=8, n_action_steps=2,
        n_obs_steps=N_OBS, num_inference_steps=4, diffusion_step_embed_dim=16,
        down_dims=(16, 32), kernel_size=3, n_groups=4, cache_frames=cache_frames,
    )
    normalizer = LinearNormalizer()
    normalizer.fit({"robot_state": torch.randn(64, 16), "action": torch.randn(64, 16)})
    for cam in CAMERAS:
        normalizer[cam] = SingleFieldLinearNormalizer.create_identity()
    policy.set_normalizer(normalizer)
    return policy.eval()


class Stream:
    """Observation histories as a robot sends them: one new frame per call and row (the
    first frame repeated until the history is full)."""

    def __init__(self, batch: int, seed: int):
        self.g = torch.Generator().manual_seed(seed)
        self.batch = batch
        self.history = []

    def next(self) -> dict[str, torch.Tensor]:
        step = {cam: torch.rand(self.batch, 3, 24, 32, generator=self.g) for cam in CAMERAS}
        step["robot_state"] = torch.randn(self.batch, 16, generator=self.g)
        self.history = (self.history or [step] * N_OBS)[1:] + [step]
        return {k: torch.stack([s[k] for s in self.history], 1) for k in step}


def _encoded_per_call(policy):
    """Images each camera's encoder receives, per call."""
    seen = {cam: [] for cam in CAMERAS}
    for cam in CAMERAS:
        policy.obs_encoder.rgb_models[cam].register_forward_pre_hook(
            lambda module, args, cam=cam: seen[cam].append(args[0].shape[0]))
    return seen


def _act(policy, obs, seed):
    return policy.predict_action(obs, generator=torch.Generator().manual_seed(seed))["action"]


def test_cached_frames_give_the_actions_of_full_encoding_encoding_each_frame_once():
    plain, cached = _policy(False), _policy(True)
    encoded = _encoded_per_call(cached)
    stream = Stream(batch=2, seed=1)  # two episodes side by side
    for call in range(5):
        obs = stream.next()
        reference = plain.encode_obs(plain.normalizer.normalize(obs))
        torch.testing.assert_close(
            cached.frame_cache.global_cond(cached.obs_encoder, cached.normalizer.normalize(obs)),
            reference, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(_act(cached, obs, call), _act(plain, obs, call),
                                   rtol=1e-5, atol=1e-5)
    # The first history costs its 3 frames per row, every later one only its new frame;
    # predict_action, after global_cond on the same history, encodes nothing.
    for cam in CAMERAS:
        assert encoded[cam] == [2 * N_OBS] + [2] * 4
    assert (cached.frame_cache.last_encoded, cached.frame_cache.last_reused) == (0, 2 * N_OBS)


def test_reset_new_weights_modes_and_episodes_encode_afresh():
    plain, cached = _policy(False), _policy(True)
    stream = Stream(batch=1, seed=2)
    _act(cached, stream.next(), 0)
    _act(cached, stream.next(), 0)
    assert cached.frame_cache.last_encoded == 1

    cached.reset()  # between episodes
    _act(cached, stream.next(), 0)
    assert cached.frame_cache.last_encoded == N_OBS

    # An optimizer step (or EMA update, or loading weights) changes the features of a frame.
    with torch.no_grad():
        for policy in (plain, cached):
            policy.obs_encoder.rgb_models["camera_0"][0].weight.mul_(1.5)
    obs = stream.next()
    torch.testing.assert_close(_act(cached, obs, 3), _act(plain, obs, 3), rtol=1e-5, atol=1e-5)
    assert cached.frame_cache.last_encoded == N_OBS

    with torch.autocast("cpu", dtype=torch.bfloat16):  # other precision, other features
        _act(cached, stream.next(), 0)
    assert cached.frame_cache.last_encoded == N_OBS

    # A new episode that was not announced by reset() shares no frame with the last one.
    _act(cached, Stream(batch=1, seed=3).next(), 0)
    assert (cached.frame_cache.last_encoded, cached.frame_cache.last_reused) == (N_OBS, 0)

    # In training mode (random crops) nothing is cached.
    cached.train()
    encoded = _encoded_per_call(cached)
    cached.predict_action(stream.next())
    assert encoded["camera_0"] == [N_OBS]


def test_cache_frames_is_a_policy_option_of_the_config():
    cfg = compose_config(TRAIN_CONFIG, "task=kuka_pouring", "+experiment=tiny")
    assert build_policy(cfg).frame_cache is None
    cfg.policy.cache_frames = True
    assert build_policy(cfg).frame_cache is not None
