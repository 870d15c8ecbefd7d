"""eval.py's overrides on a checkpoint's config: config groups fill the node Hydra puts them
in, one that changes the network is refused naming it, older checkpoints still load."""

import pytest
from helpers import compose_config, tiny_config
from omegaconf import OmegaConf

from diffpour.common.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from diffpour.common.config import instantiate, select_shape_meta
from diffpour.policy.loading import config_from_checkpoint
from diffpour.workspace.evaluate import EVAL_LOG, apply_overrides, evaluate
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import (
    TrainDiffusionUnetHybridWorkspace,
)


@pytest.fixture(scope="module")
def checkpoint(synthetic_store, tmp_path_factory):
    """A single-view tiny checkpoint (tiny_cnn encoders, normaliser fitted, no training)."""
    cfg = tiny_config(synthetic_store(seed=4, cameras=("camera_0",)), "obs=single_view")
    workspace = TrainDiffusionUnetHybridWorkspace(cfg, output_dir=tmp_path_factory.mktemp("run"))
    normalizer = instantiate(cfg.task.dataset).get_normalizer()
    workspace.model.set_normalizer(normalizer)
    workspace.ema_model.set_normalizer(normalizer)
    return workspace.save_checkpoint()


def _evaluate(checkpoint, out_dir, *overrides):
    overrides = [f"checkpoint={checkpoint}", f"output_dir={out_dir}", *overrides]
    return evaluate(compose_config("eval", *overrides), overrides)


def test_config_groups_fill_the_node_their_package_names(checkpoint):
    overrides = ["rgb_model=resnet34", "noise_scheduler=ddim"]
    cfg = config_from_checkpoint(load_checkpoint(checkpoint))
    assert apply_overrides(cfg, compose_config("eval", *overrides), overrides) == overrides
    assert cfg.policy.obs_encoder.rgb_model.name == "resnet34"
    assert cfg.policy.noise_scheduler._target_ == "diffusers.DDIMScheduler"
    assert "rgb_model" not in cfg and "noise_scheduler" not in cfg
    with pytest.raises(ValueError, match=r"\+experiment=tiny would change many keys"):
        apply_overrides(cfg, compose_config("eval", "+experiment=tiny"), ["+experiment=tiny"])


def test_an_override_that_changes_the_network_is_refused_naming_it(checkpoint, tmp_path):
    with pytest.raises(CheckpointError) as refused:
        _evaluate(checkpoint, tmp_path, "rgb_model=resnet34")
    message = str(refused.value)
    assert "with the overrides ['rgb_model=resnet34'] does not fit the requested config" in message
    assert "\n" not in message
    assert not (tmp_path / EVAL_LOG).exists()


def test_a_group_override_that_fits_the_weights_is_applied(checkpoint, tmp_path):
    log = _evaluate(checkpoint, tmp_path, "rgb_model=tiny_cnn", "noise_scheduler=ddim",
                    "policy.num_inference_steps=2")
    assert log["overrides"] == ["rgb_model=tiny_cnn", "noise_scheduler=ddim",
                                "policy.num_inference_steps=2"]
    assert log["metrics"]["offline/action_mse"] > 0
    assert "diffusers.DDIMScheduler" in (tmp_path / "eval_config.yaml").read_text()


def test_a_checkpoint_with_a_materialised_shape_meta_still_follows_an_obs_override(
    checkpoint, tmp_path
):
    # Checkpoints saved before shape_meta was an interpolation hold its value.
    stored = load_checkpoint(checkpoint)
    source = OmegaConf.create(stored.config_source_yaml)
    assert OmegaConf.is_interpolation(source, "shape_meta")
    source.shape_meta = select_shape_meta(source.task.shape_meta, source.obs["keys"])
    old = save_checkpoint(tmp_path / "old.ckpt", stored.config_yaml, stored.state,
                          config_source_yaml=OmegaConf.to_yaml(source))
    cfg = config_from_checkpoint(load_checkpoint(old))
    assert OmegaConf.is_interpolation(cfg, "shape_meta")
    assert cfg.shape_meta == OmegaConf.create(stored.config_yaml).shape_meta
    with pytest.raises(ValueError, match=r"trained with obs=single_view .*\['obs=multi_view'\]"):
        _evaluate(old, tmp_path / "eval", "obs=multi_view")
