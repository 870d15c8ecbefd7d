"""MultiImageObsEncoder: feature order and size, crops, shared model, freezing."""

import pytest
import torch
from diffusers import DDPMScheduler

from diffpour.model.vision.crop_randomizer import CropRandomizer
from diffpour.model.vision.multi_image_obs_encoder import MultiImageObsEncoder
from diffpour.model.vision.resnet import get_resnet
from diffpour.policy.diffusion_unet_hybrid_image_policy import DiffusionUnetHybridImagePolicy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_shape_meta(h=64, w=80):
    return {
        "obs": {
            "camera_1": {"shape": [3, h, w], "type": "rgb"},
            "camera_0": {"shape": [3, h, w], "type": "rgb"},
            "robot_state": {"shape": [16], "type": "low_dim"},
            "joint_torque": {"shape": [14], "type": "low_dim"},
        },
        "action": {"shape": [16]},
    }


def thesis_shape_meta(cameras=("camera_0", "camera_1", "camera_2"), torque=True):
    obs = {cam: {"shape": [3, 240, 320], "type": "rgb"} for cam in cameras}
    obs["robot_state"] = {"shape": [16], "type": "low_dim"}
    if torque:
        obs["joint_torque"] = {"shape": [14], "type": "low_dim"}
    return {"obs": obs, "action": {"shape": [16]}}


def random_obs(shape_meta, batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {k: torch.rand(batch, *m["shape"], generator=g) for k, m in shape_meta["obs"].items()}


def test_thesis_variants_have_the_documented_feature_sizes():
    scheduler = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")
    for meta, dim in (
        (thesis_shape_meta(("camera_0",), torque=False), 64 + 16),
        (thesis_shape_meta(torque=False), 3 * 64 + 16),
        (thesis_shape_meta(), 3 * 64 + 16 + 14),
    ):
        encoder = MultiImageObsEncoder(meta, get_resnet("resnet18"), crop_shape=(216, 288))
        assert encoder.output_shape() == (dim,)
        assert encoder.rgb_keys == sorted(k for k in meta["obs"] if k.startswith("camera"))
    policy = DiffusionUnetHybridImagePolicy(
        meta, scheduler, encoder, horizon=8, n_action_steps=6, n_obs_steps=3
    )
    assert policy.model.global_cond_dim == 666


def test_features_are_rgb_keys_sorted_then_low_dim_keys_sorted():
    meta = tiny_shape_meta()
    encoder = MultiImageObsEncoder(meta, get_resnet("resnet18"), crop_shape=(56, 72)).eval()
    assert encoder.rgb_keys == ["camera_0", "camera_1"]
    assert encoder.low_dim_keys == ["joint_torque", "robot_state"]
    obs = random_obs(meta)
    with torch.no_grad():
        features = encoder(obs)
        cam0 = encoder.rgb_models["camera_0"](obs["camera_0"][:, :, 4:60, 4:76])
        cam1 = encoder.rgb_models["camera_1"](obs["camera_1"][:, :, 4:60, 4:76])
    assert features.shape == (2, 64 + 64 + 14 + 16) == (2, encoder.output_shape()[0])
    torch.testing.assert_close(features[:, :64], cam0)
    torch.testing.assert_close(features[:, 64:128], cam1)
    torch.testing.assert_close(features[:, 128:142], obs["joint_torque"])
    torch.testing.assert_close(features[:, 142:], obs["robot_state"])
    # Separate cameras have separate (independently updated) encoders.
    assert encoder.rgb_models["camera_0"] is not encoder.rgb_models["camera_1"]


def test_crop_is_random_in_training_and_centred_in_eval():
    h, w = 240, 320
    rows = torch.arange(h).view(1, 1, h, 1).float()
    cols = torch.arange(w).view(1, 1, 1, w).float()
    image = (rows * 1000 + cols).expand(64, 3, h, w)  # each pixel encodes its position
    crop = CropRandomizer((216, 288))

    crop.eval()
    centred = crop(image)
    assert centred.shape == (64, 3, 216, 288)
    assert centred[0, 0, 0, 0].item() == 12 * 1000 + 16

    crop.train()
    torch.manual_seed(0)
    crops = crop(image)
    assert crops.shape == (64, 3, 216, 288)
    tops = (crops[:, 0, 0, 0] // 1000).long()
    lefts = (crops[:, 0, 0, 0] % 1000).long()
    assert tops.min() >= 0 and tops.max() <= 24 and lefts.min() >= 0 and lefts.max() <= 32
    assert len(set(zip(tops.tolist(), lefts.tolist(), strict=True))) > 30
    # Each crop is a contiguous window of its own image.
    expected = (tops.view(-1, 1, 1) + torch.arange(216).view(1, -1, 1)) * 1000 + (
        lefts.view(-1, 1, 1) + torch.arange(288).view(1, 1, -1)
    )
    torch.testing.assert_close(crops[:, 1], expected.float())
    torch.manual_seed(0)
    torch.testing.assert_close(crop(image), crops)  # reproducible from the torch seed

    with pytest.raises(ValueError, match="cannot crop 216x288 from images of 100x320"):
        crop(image[:, :, :100])


def test_shared_model_encodes_every_camera_with_one_network():
    meta = tiny_shape_meta()
    encoder = MultiImageObsEncoder(
        meta, get_resnet("resnet18"), crop_shape=None, share_rgb_model=True, imagenet_norm=True
    ).eval()
    assert list(encoder.rgb_models) == ["shared"]
    obs = random_obs(meta)
    obs["camera_1"] = obs["camera_0"].clone()
    with torch.no_grad():
        features = encoder(obs)
    torch.testing.assert_close(features[:, :64], features[:, 64:128])


def test_freezing_needs_pretrained_weights_and_then_stops_gradients(tmp_path):
    meta = tiny_shape_meta()
    with pytest.raises(ValueError, match="freeze_rgb=True but the rgb model is randomly"):
        MultiImageObsEncoder(meta, get_resnet("resnet18"), crop_shape=None, freeze_rgb=True)

    path = tmp_path / "trunk.pth"
    torch.save(get_resnet("resnet18", norm="batch").backbone.state_dict(), path)
    rgb = get_resnet("resnet18", weights=path, norm="batch")
    encoder = MultiImageObsEncoder(meta, rgb, crop_shape=None, freeze_rgb=True)
    encoder.train()
    assert all(not m.training for m in encoder.rgb_models.values())
    assert not any(p.requires_grad for p in encoder.rgb_models.parameters())
    running_mean = rgb.backbone.bn1.running_mean.clone()
    obs = random_obs(meta)
    obs["robot_state"].requires_grad_(True)
    encoder(obs).sum().backward()
    assert all(p.grad is None for p in encoder.rgb_models.parameters())
    assert obs["robot_state"].grad is not None
    # Eval-mode BatchNorm: statistics do not drift while training the rest.
    torch.testing.assert_close(rgb.backbone.bn1.running_mean, running_mean)


def test_bad_observations_are_refused_with_key_and_shapes():
    meta = tiny_shape_meta()
    encoder = MultiImageObsEncoder(meta, get_resnet("resnet18"), crop_shape=(56, 72))
    obs = random_obs(meta)
    del obs["joint_torque"]
    with pytest.raises(ValueError, match=r"missing key 'joint_torque' \(expected shape \(B, 14\)"):
        encoder(obs)
    obs = random_obs(meta)
    obs["camera_0"] = torch.rand(2, 3, 60, 80)
    with pytest.raises(
        ValueError,
        match=r"'camera_0': expected shape \(B, 3, 64, 80\), found \(2, 3, 60, 80\)",
    ):
        encoder(obs)
    with pytest.raises(ValueError, match="crop 70x28 is larger than the 64x80 image"):
        MultiImageObsEncoder(meta, get_resnet("resnet18"), crop_shape=(70, 28))
    tiny = MultiImageObsEncoder(tiny_shape_meta(24, 32), get_resnet("resnet18"), crop_shape=None)
    with pytest.raises(ValueError, match="images of 24x32 give a 1x1 feature map"):
        tiny(random_obs(tiny_shape_meta(24, 32)))
