"""torchrun from scratch: two gloo ranks train as one process on their global batch would;
ranks killed mid-run leave the last checkpoint valid, and a rerun in one process resumes."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from launch_helpers import (
    REPO,
    assert_trained_alike,
    process_env,
    run,
    tiny_overrides,
    torchrun,
    train_in_process,
)
from train_pausing_in_save import PAUSE_ENV
from train_pausing_in_save import SCRIPT as TRAIN_PAUSING_IN_SAVE

from diffpour.common.checkpoint import load_checkpoint
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import LOG_FILE

pytestmark = pytest.mark.slow  # trainings in this process and under torchrun

COMMON = ["training.num_epochs=2", "training.checkpoint_every=1", "training.lr_warmup_steps=0",
          "optimizer.lr=1e-3"]


@pytest.fixture(scope="module")
def dataset_path(synthetic_store):
    return synthetic_store(seed=11)


def _children(pid: int) -> list[int]:
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # the process ended meanwhile
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _kill_ranks_in_the_second_save(cmd, cwd, marker) -> None:
    """Run ``cmd`` until rank 0 stops itself inside its second checkpoint write (epoch 2),
    then SIGKILL the other rank (a rank lost mid-run) and rank 0 (its write half done)."""
    agent = subprocess.Popen(cmd, cwd=cwd, env=process_env(**{PAUSE_ENV: f"{marker}:2"}),
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 240
        while not (marker.exists() and marker.read_text()):
            if agent.poll() is not None:
                pytest.fail(f"training ended before the checkpoint write:\n{agent.stdout.read()}")
            if time.monotonic() > deadline:
                pytest.fail("training never reached the second checkpoint write")
            time.sleep(0.2)
        rank0 = int(marker.read_text())
        others = [pid for pid in _children(agent.pid) if pid != rank0]
        assert len(others) == 1, f"torchrun's workers: {_children(agent.pid)}, rank 0 {rank0}"
        os.kill(others[0], signal.SIGKILL)
        os.kill(rank0, signal.SIGKILL)
        assert agent.wait(timeout=120) != 0, "torchrun reports the lost ranks"
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        agent.stdout.close()


def test_two_ranks_killed_mid_run_resume_in_one_process(tmp_path, dataset_path):
    # The reference: one process on global batches of 8, one epoch, then resumed to two.
    single_1, initial = train_in_process(tmp_path / "single", *tiny_overrides(dataset_path),
                                         *COMMON, "dataloader.batch_size=8",
                                         "training.max_epochs_per_run=1")
    single_2, _ = train_in_process(tmp_path / "single", *tiny_overrides(dataset_path), *COMMON,
                                   "dataloader.batch_size=8")

    # Two ranks of 4 from scratch. No hydra.run.dir: both ranks must resolve the same default
    # outputs/<date>/<time>_... directory.
    launch = tmp_path / "launch"
    launch.mkdir()
    _kill_ranks_in_the_second_save(
        torchrun(2, *tiny_overrides(dataset_path), *COMMON, "dataloader.batch_size=4",
                 script=TRAIN_PAUSING_IN_SAVE),
        launch, tmp_path / "paused_in_save",
    )
    run_dirs = [p for p in (launch / "outputs").glob("*/*") if p.is_dir()]
    assert len(run_dirs) == 1, run_dirs
    checkpoints = run_dirs[0] / "checkpoints"
    partial = list(checkpoints.glob(".latest.ckpt.*.tmp"))
    assert len(partial) == 1 and partial[0].stat().st_size > 0, "killed inside the write"
    epoch_1 = load_checkpoint(checkpoints / "latest.ckpt").state
    assert_trained_alike(epoch_1, single_1, initial)

    # Rerun as one process on the same global batch: another world size resumes the run.
    output = run([sys.executable, str(REPO / "train.py"), *tiny_overrides(dataset_path),
                  *COMMON, "dataloader.batch_size=8", f"hydra.run.dir={run_dirs[0]}"])
    assert "Resuming from" in output and "(epoch 1," in output
    assert not list(checkpoints.glob(".*.tmp"))
    steps = [json.loads(line)["global_step"]
             for line in (run_dirs[0] / LOG_FILE).read_text().splitlines()]
    assert steps == list(range(6)), "every step logged exactly once"
    assert_trained_alike(load_checkpoint(checkpoints / "latest.ckpt").state, single_2, initial)
