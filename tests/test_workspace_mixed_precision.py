"""training.mixed_precision (bf16 autocast), channels-last image encoders, thread settings."""

import math

import pytest
import torch
from helpers import tiny_config
from torch.utils.data import DataLoader

from diffpour.common.checkpoint import load_checkpoint
from diffpour.common.config import instantiate
from diffpour.common.precision import autocast, check_mixed_precision
from diffpour.model.vision.multi_image_obs_encoder import MultiImageObsEncoder
from diffpour.model.vision.resnet import get_resnet
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import (
    TrainDiffusionUnetHybridWorkspace,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset_path(synthetic_store):
    return synthetic_store(seed=5)


def _policy_and_batch(cfg):
    """The workspace's policy with the dataset's normalizer, and the first training batch."""
    workspace = TrainDiffusionUnetHybridWorkspace(cfg)
    dataset = instantiate(cfg.task.dataset)
    workspace.model.set_normalizer(dataset.get_normalizer())
    batch = next(iter(DataLoader(dataset, batch_size=4, shuffle=False)))
    return workspace, batch


def _seeded_loss(workspace, batch, mode):
    torch.manual_seed(0)  # the same crops, noise and timesteps for every call
    with autocast(mode, "cpu"):
        return workspace.model.compute_loss(batch)


def test_bf16_run_trains_fp32_weights_and_writes_an_fp32_checkpoint(dataset_path, tmp_path):
    cfg = tiny_config(dataset_path, "training.mixed_precision=bf16", "training.num_epochs=1",
                      "training.max_train_steps=2", "training.sample_every=100",
                      "training.rollout_every=100")
    workspace = TrainDiffusionUnetHybridWorkspace(cfg, output_dir=tmp_path)
    before = {k: v.clone() for k, v in workspace.model.state_dict().items()}
    seen = {"train": set(), "val": set()}
    workspace.model.model.register_forward_hook(lambda m, i, out: seen["train"].add(out.dtype))
    workspace.ema_model.model.register_forward_hook(lambda m, i, out: seen["val"].add(out.dtype))

    log = workspace.run()

    # The UNet ran in bf16 for the training steps and the (EMA) validation loss ...
    assert seen == {"train": {torch.bfloat16}, "val": {torch.bfloat16}}
    # ... while the losses are finite and the float32 weights moved.
    assert math.isfinite(log["train_loss"]) and math.isfinite(log["val_loss"])
    state = load_checkpoint(tmp_path / "checkpoints" / "latest.ckpt").state
    for part in ("model", "ema_model"):
        floats = {k: v for k, v in state[part].items() if v.is_floating_point()}
        assert floats and {v.dtype for v in floats.values()} == {torch.float32}, part
    assert any(not torch.equal(before[k], v) for k, v in state["model"].items())
    moments = [v for s in state["optimizer"]["state"].values() for k, v in s.items()
               if k != "step"]
    assert moments and {v.dtype for v in moments} == {torch.float32}


def test_bf16_and_fp32_losses_of_one_batch_agree(dataset_path):
    workspace, batch = _policy_and_batch(tiny_config(dataset_path))
    fp32 = _seeded_loss(workspace, batch, "no")
    bf16 = _seeded_loss(workspace, batch, "bf16")
    assert fp32.dtype == bf16.dtype == torch.float32
    assert bf16.item() == pytest.approx(fp32.item(), rel=0.02)
    assert bf16.item() != fp32.item(), "autocast changed nothing: did bf16 run at all?"


def test_bad_mixed_precision_value_names_key_allowed_and_found(dataset_path):
    cfg = tiny_config(dataset_path, "training.mixed_precision=fp16")
    with pytest.raises(ValueError, match=r"training.mixed_precision must be one of "
                       r"\['bf16', 'no'\], found 'fp16'"):
        TrainDiffusionUnetHybridWorkspace(cfg)
    # An unquoted YAML `no` arrives as False and means "no"; true is not a mode.
    assert check_mixed_precision(False) == "no"
    with pytest.raises(ValueError, match="found True"):
        check_mixed_precision(True)


def test_threads_are_applied_before_the_model_is_built(dataset_path):
    torch.set_num_threads(2)  # the fixture restores the previous setting
    cfg = tiny_config(dataset_path, "training.num_threads=1",
                      f"training.num_interop_threads={torch.get_num_interop_threads()}")
    TrainDiffusionUnetHybridWorkspace(cfg)
    assert torch.get_num_threads() == 1


def test_channels_last_policy_matches_the_default_layout(dataset_path):
    default, batch = _policy_and_batch(tiny_config(dataset_path))
    fast, _ = _policy_and_batch(tiny_config(dataset_path, "policy.obs_encoder.channels_last=true"))
    convs = [m for m in fast.model.obs_encoder.rgb_models.modules()
             if isinstance(m, torch.nn.Conv2d)]
    assert convs and all(c.weight.is_contiguous(memory_format=torch.channels_last)
                         for c in convs)
    # Same seed, same weights: only the memory layout differs.
    for key, value in default.model.state_dict().items():
        assert torch.equal(value, fast.model.state_dict()[key]), key
    reference = _seeded_loss(default, batch, "no")
    loss = _seeded_loss(fast, batch, "no")
    assert loss.item() == pytest.approx(reference.item(), rel=1e-5, abs=1e-6)
    reference.backward()
    loss.backward()
    for (name, p), q in zip(default.model.named_parameters(), fast.model.parameters(),
                            strict=True):
        torch.testing.assert_close(q.grad, p.grad, rtol=1e-4, atol=1e-5, msg=name)


def test_channels_last_resnet_encoder_matches_the_default_layout():
    meta = {"obs": {"camera_0": {"shape": [3, 64, 80], "type": "rgb"},
                    "robot_state": {"shape": [16], "type": "low_dim"}},
            "action": {"shape": [16]}}
    torch.manual_seed(0)
    reference = MultiImageObsEncoder(meta, get_resnet("resnet18"), crop_shape=(56, 72)).eval()
    fast = MultiImageObsEncoder(meta, get_resnet("resnet18"), crop_shape=(56, 72),
                                channels_last=True).eval()
    fast.load_state_dict(reference.state_dict())
    assert fast.rgb_models["camera_0"].backbone.conv1.weight.is_contiguous(
        memory_format=torch.channels_last)
    obs = {"camera_0": torch.rand(2, 3, 64, 80), "robot_state": torch.rand(2, 16)}
    torch.testing.assert_close(fast(obs), reference(obs), rtol=1e-4, atol=1e-5)
