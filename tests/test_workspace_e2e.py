"""End to end through the real entry points: the ablation sweep, resume, eval, bad input."""

import json
from pathlib import Path

import pytest
import torch
from helpers import compose_config, run_script, tiny_config

from diffpour.common.checkpoint import CheckpointError, load_checkpoint
from diffpour.dataset.synthetic import write_synthetic_pouring_dataset
from diffpour.env_runner.offline_eval import KUKA_ACTION_NAMES, RESULT_FILE
from diffpour.workspace.evaluate import EVAL_LOG, evaluate
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import (
    LOG_FILE,
    TrainDiffusionUnetHybridWorkspace,
)

VARIANTS = {
    "single_view": ["camera_0", "robot_state"],
    "multi_view": ["camera_0", "camera_1", "camera_2", "robot_state"],
    "multi_view_torque": ["camera_0", "camera_1", "camera_2", "robot_state", "joint_torque"],
}


def _sweep(dataset_path, sweep_dir, *extra) -> str:
    proc = run_script(
        "train.py", "-m", "obs=" + ",".join(VARIANTS), "task=kuka_pouring", "+experiment=tiny",
        f"task.dataset_path={dataset_path}", f"hydra.sweep.dir={sweep_dir}",
        "logging.mode=offline", "training.num_epochs=2", *extra,
    )
    return proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def dataset_path(synthetic_store):
    return synthetic_store(seed=1)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory, dataset_path):
    """The ablation sweep, stopped after one epoch and resumed to two."""
    sweep_dir = tmp_path_factory.mktemp("sweep")
    _sweep(dataset_path, sweep_dir, "training.max_epochs_per_run=1")
    first = {
        variant: load_checkpoint(_run_dir(sweep_dir, variant) / "checkpoints" / "latest.ckpt")
        for variant in VARIANTS
    }
    resumed_out = _sweep(dataset_path, sweep_dir)
    return sweep_dir, first, resumed_out


def _run_dir(sweep_dir, variant):
    matches = [p for p in Path(sweep_dir).iterdir() if f"obs-{variant}__" in p.name + "__"]
    assert len(matches) == 1, f"one run directory named after {variant}: {matches}"
    return matches[0]


@pytest.mark.slow
def test_sweep_trains_checkpoints_and_resumes_every_variant(sweep):
    sweep_dir, first, resumed_out = sweep
    assert resumed_out.count("Resuming from") == len(VARIANTS)
    for variant, keys in VARIANTS.items():
        run_dir = _run_dir(sweep_dir, variant)
        assert first[variant].state["counters"]["epoch"] == 1
        latest = load_checkpoint(run_dir / "checkpoints" / "latest.ckpt")
        counters = latest.state["counters"]
        assert (counters["epoch"], counters["global_step"]) == (2, 6)
        # Training time adds up over the resume: both halves ran.
        assert counters["train_seconds"] > first[variant].state["counters"]["train_seconds"] > 0

        # The resolved config of the run, in the run directory and inside the checkpoint.
        for text in ((run_dir / "config.yaml").read_text(), latest.config_yaml):
            assert f"name: {variant}" in text
        stored = latest.state["model"]
        assert sorted(k.split(".")[2] for k in stored if k.startswith("obs_encoder.rgb_models.")
                      and k.endswith(".0.weight")) == [k for k in keys if k.startswith("camera")]
        assert set(latest.state) >= {"model", "ema_model", "ema", "optimizer", "lr_scheduler",
                                     "topk", "rng", "counters"}
        # Top-k by train_loss (k=2 in the tiny preset), as hard links or copies of latest.
        topk = sorted(p.name for p in (run_dir / "checkpoints").glob("epoch=*.ckpt"))
        assert topk == sorted(latest.state["topk"]["entries"]) and 1 <= len(topk) <= 2

        records = [json.loads(line) for line in (run_dir / LOG_FILE).read_text().splitlines()]
        assert [r["global_step"] for r in records] == list(range(6))
        epoch_ends = [r for r in records if "val_loss" in r]
        assert [r["epoch"] for r in epoch_ends] == [0, 1]
        assert all("train_action_mse_error" in r and "lr" in r for r in epoch_ends)
        assert list((run_dir / "wandb").glob("offline-run-*")), "wandb offline files"


@pytest.mark.slow
def test_eval_py_reports_per_dimension_action_error(sweep, tmp_path):
    run_dir = _run_dir(sweep[0], "multi_view_torque")
    out_dir = tmp_path / "eval"
    run_script("eval.py", f"checkpoint={run_dir / 'checkpoints' / 'latest.ckpt'}",
               f"output_dir={out_dir}")
    log = json.loads((out_dir / EVAL_LOG).read_text())
    assert log["obs"] == "multi_view_torque" and log["use_ema"] is True
    assert log["epoch"] == 2
    metrics = log["metrics"]
    per_dim = [metrics[f"offline/action_mse/{name}"] for name in KUKA_ACTION_NAMES]
    assert all(v > 0 for v in per_dim)
    assert metrics["offline/action_mse"] == pytest.approx(sum(per_dim) / len(per_dim))
    detail = json.loads((out_dir / RESULT_FILE).read_text())
    assert list(detail["action_mse_per_dim"]) == KUKA_ACTION_NAMES


@pytest.mark.slow
def test_eval_uses_the_checkpoints_own_config_and_weights(sweep, tmp_path, one_torch_thread):
    checkpoint = _run_dir(sweep[0], "single_view") / "checkpoints" / "latest.ckpt"
    logs = {}
    for use_ema in ("true", "false"):
        overrides = [f"checkpoint={checkpoint}", f"output_dir={tmp_path / use_ema}",
                     f"use_ema={use_ema}", "policy.num_inference_steps=4"]
        # The current default obs variant (multi_view_torque) must not leak into the eval.
        logs[use_ema] = evaluate(compose_config("eval", *overrides), overrides)
    assert logs["true"]["obs"] == "single_view"
    assert logs["true"]["overrides"] == ["policy.num_inference_steps=4"]
    assert "num_inference_steps: 4" in (tmp_path / "true" / "eval_config.yaml").read_text()
    assert logs["true"]["metrics"] != logs["false"]["metrics"], "EMA and raw weights differ"


@pytest.mark.slow
def test_eval_refuses_overrides_the_checkpoint_does_not_fit(sweep, tmp_path, one_torch_thread):
    checkpoint = _run_dir(sweep[0], "multi_view") / "checkpoints" / "latest.ckpt"
    base = [f"checkpoint={checkpoint}", f"output_dir={tmp_path}"]
    overrides = [*base, "obs=multi_view_torque"]
    with pytest.raises(ValueError, match=r"trained with obs=multi_view .*\['obs=multi_view_"
                       r"torque'\] ask for .*'joint_torque': \[14\]"):
        evaluate(compose_config("eval", *overrides), overrides)
    overrides = [*base, "policy.down_dims=[8,16]"]
    with pytest.raises(CheckpointError, match=r"does not fit the requested config: 2 missing: "
                       r".*resized: model\..*\(checkpoint \[16, 16, 3\], config \[8, 16, 3\]\)"):
        evaluate(compose_config("eval", *overrides), overrides)
    assert not (tmp_path / EVAL_LOG).exists()


def test_dataset_that_does_not_fit_the_variant_stops_before_training(tmp_path, one_torch_thread):
    single_camera = write_synthetic_pouring_dataset(
        tmp_path / "one_camera.zarr", n_episodes=2, episode_length=12, image_shape=(48, 64),
        cameras=("camera_0",),
    )
    cfg = tiny_config(single_camera, "obs=multi_view")
    workspace = TrainDiffusionUnetHybridWorkspace(cfg, output_dir=tmp_path / "run")
    before = {k: v.clone() for k, v in workspace.model.state_dict().items()}
    with pytest.raises(ValueError, match=r"(?s)one_camera.zarr.*camera_1.*camera_2"):
        workspace.run()
    assert not (tmp_path / "run" / "checkpoints").exists()
    assert all(torch.equal(v, workspace.model.state_dict()[k]) for k, v in before.items())


def test_unknown_variant_lists_the_available_ones():
    proc = run_script("train.py", "obs=stereo_view", "--cfg", "job", check=False)
    assert proc.returncode != 0
    out = proc.stdout + proc.stderr
    assert "Could not find 'obs/stereo_view'" in out
    for variant in VARIANTS:
        assert f"\t{variant}\n" in out


def test_cfg_job_prints_the_variants_shape_meta():
    proc = run_script("train.py", "obs=single_view", "--cfg", "job", "--resolve")
    assert "shape_meta:\n  obs:\n    camera_0:\n" in proc.stdout
    assert "\n    robot_state:\n      shape:\n      - 16\n" in proc.stdout
    top_level = proc.stdout.split("\nshape_meta:\n", 1)[1].split("\nhorizon:", 1)[0]
    assert "camera_1" not in top_level and "joint_torque" not in top_level
