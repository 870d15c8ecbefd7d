"""Resuming a run: split training equals straight training, and SIGKILL never corrupts it."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from helpers import REPO, tiny_config
from train_pausing_in_save import PAUSE_ENV
from train_pausing_in_save import SCRIPT as TRAIN_PAUSING_IN_SAVE

from diffpour.common.checkpoint import load_checkpoint
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import (
    LOG_FILE,
    TrainDiffusionUnetHybridWorkspace,
)


@pytest.fixture(scope="module")
def dataset_path(synthetic_store):
    return synthetic_store(seed=3)


@pytest.fixture
def deterministic():
    threads = torch.get_num_threads()  # the tiny preset sets 1 thread for this process
    yield
    torch.use_deterministic_algorithms(False)
    torch.set_num_threads(threads)


def _config(dataset_path, *overrides):
    return tiny_config(dataset_path, "training.deterministic=true", "training.num_epochs=4",
                       "training.checkpoint_every=1", "training.sample_every=2", *overrides)


def _train(dataset_path, output_dir, *overrides):
    workspace = TrainDiffusionUnetHybridWorkspace(
        _config(dataset_path, *overrides), output_dir=output_dir
    )
    workspace.run()
    return load_checkpoint(Path(output_dir) / "checkpoints" / "latest.ckpt").state


def _losses(output_dir):
    lines = (Path(output_dir) / LOG_FILE).read_text().splitlines()
    return [(r["global_step"], r["train_loss"]) for r in map(json.loads, lines)]


@pytest.mark.slow
def test_split_run_ends_where_the_straight_run_ends(tmp_path, dataset_path, deterministic):
    straight = _train(dataset_path, tmp_path / "straight")

    first_half = _train(dataset_path, tmp_path / "split", "training.max_epochs_per_run=2")
    assert first_half["counters"]["epoch"] == 2
    resumed = _train(dataset_path, tmp_path / "split")
    for counters in (resumed["counters"], straight["counters"]):
        assert (counters["epoch"], counters["global_step"]) == (4, 12)
    # Training time adds up over the resume.
    assert resumed["counters"]["train_seconds"] > first_half["counters"]["train_seconds"] > 0

    for part in ("model", "ema_model"):
        assert straight[part].keys() == resumed[part].keys()
        for key, value in straight[part].items():
            assert torch.equal(value, resumed[part][key]), f"{part}.{key} differs"
    assert straight["lr_scheduler"]["last_epoch"] == resumed["lr_scheduler"]["last_epoch"]
    assert straight["topk"]["entries"] == resumed["topk"]["entries"]
    # The JSON log holds one history, identical to the straight run's.
    assert _losses(tmp_path / "split") == _losses(tmp_path / "straight")


def test_training_time_budget_stops_the_run_and_snapshots_mark_the_minutes(
    tmp_path, dataset_path, deterministic
):
    # Budgets far below one epoch's time: one epoch runs, then the budget is spent.
    state = _train(dataset_path, tmp_path / "budget", "training.max_train_minutes=1e-6",
                   "checkpoint.snapshot_every_minutes=1e-6")
    assert state["counters"]["epoch"] == 1
    assert state["counters"]["train_seconds"] > 0
    snapshots = sorted((tmp_path / "budget" / "checkpoints").glob("snapshot_min=*.ckpt"))
    assert [p.name for p in snapshots] == ["snapshot_min=0000.ckpt"]
    assert load_checkpoint(snapshots[0]).state["counters"]["epoch"] == 1
    logged = [json.loads(line) for line in (tmp_path / "budget" / LOG_FILE).read_text()
              .splitlines()]
    assert logged[-1]["train_minutes"] == pytest.approx(state["counters"]["train_seconds"] / 60)
    # Resuming a run whose budget is spent trains no further.
    again = _train(dataset_path, tmp_path / "budget", "training.max_train_minutes=1e-6")
    assert again["counters"]["epoch"] == 1


def _start_training(dataset_path, run_dir, env):
    cmd = [
        sys.executable, str(TRAIN_PAUSING_IN_SAVE), "task=kuka_pouring", "+experiment=tiny",
        f"task.dataset_path={dataset_path}",
        f"hydra.run.dir={run_dir}", "logging.mode=disabled", "training.num_epochs=3",
    ]
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


@pytest.mark.slow
def test_sigkill_during_a_checkpoint_write_resumes_from_the_last_complete_one(
    tmp_path, dataset_path
):
    run_dir = tmp_path / "run"
    marker = tmp_path / "paused_in_save"
    # Pause inside the second save (epoch 2); one thread, as the tiny model needs no more.
    env = {**os.environ, PAUSE_ENV: f"{marker}:2", "OMP_NUM_THREADS": "1"}
    proc = _start_training(dataset_path, run_dir, env)
    try:
        deadline = time.monotonic() + 240
        while not marker.exists():
            if proc.poll() is not None:
                pytest.fail(f"training ended before the checkpoint write:\n{proc.stdout.read()}")
            if time.monotonic() > deadline:
                pytest.fail("training never reached the second checkpoint write")
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()

    checkpoints = run_dir / "checkpoints"
    partial = list(checkpoints.glob(".latest.ckpt.*.tmp"))
    assert len(partial) == 1 and partial[0].stat().st_size > 0, "killed inside the write"
    assert load_checkpoint(checkpoints / "latest.ckpt").state["counters"]["epoch"] == 1

    env.pop(PAUSE_ENV)
    proc = _start_training(dataset_path, run_dir, env)
    output, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, output
    assert "Resuming from" in output and "(epoch 1," in output
    assert load_checkpoint(checkpoints / "latest.ckpt").state["counters"]["epoch"] == 3
    assert not list(checkpoints.glob(".*.tmp"))
    steps = [step for step, _ in _losses(run_dir)]
    assert steps == list(range(9)), "every step logged exactly once"


def test_gradient_accumulation_steps_once_per_group(tmp_path, dataset_path, deterministic):
    state = _train(dataset_path, tmp_path / "accumulate", "training.num_epochs=2",
                   "training.gradient_accumulate_every=2", "training.max_grad_norm=0.5")
    # 3 batches per epoch in groups of 2: two optimizer steps (2 + 1 batches) per epoch,
    # and the EMA follows every optimizer step.
    assert state["lr_scheduler"]["last_epoch"] == 4
    assert state["ema"]["optimization_step"] == 4
    assert state["counters"]["global_step"] == 6
    assert all(s["step"].item() == 4 for s in state["optimizer"]["state"].values())
