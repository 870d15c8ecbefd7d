"""torchrun resuming a one-process run: two gloo ranks on the CPU continue it as one process
on their global batch would (gradient accumulation included), logging on rank 0 only."""

import json
import shutil
from pathlib import Path

import pytest
from launch_helpers import assert_trained_alike, run, tiny_overrides, torchrun, train_in_process

from diffpour.common.checkpoint import load_checkpoint
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import LOG_FILE

pytestmark = pytest.mark.slow  # trainings in this process and under torchrun

# 3 batches an epoch in accumulation groups of 2 (the second group has one batch), so the
# ranks also keep a micro-batch's gradients local (DDP no_sync) until the step.
COMMON = ["training.num_epochs=2", "training.gradient_accumulate_every=2",
          "training.sample_every=1", "training.lr_warmup_steps=0", "optimizer.lr=1e-3"]


@pytest.fixture(scope="module")
def dataset_path(synthetic_store):
    return synthetic_store(seed=7)


def _train(dataset_path, output_dir, *overrides):
    return train_in_process(output_dir, *tiny_overrides(dataset_path), *COMMON, *overrides)


def _log(run_dir):
    return [json.loads(line) for line in (Path(run_dir) / LOG_FILE).read_text().splitlines()]


def test_two_ranks_resume_a_one_process_run_as_one_process_would(tmp_path, dataset_path):
    # One process on global batches of 8: one epoch; a copy of the run; then the second epoch.
    single_dir, ranks_dir = tmp_path / "single", tmp_path / "ranks"
    _train(dataset_path, single_dir, "dataloader.batch_size=8", "training.max_epochs_per_run=1")
    shutil.copytree(single_dir, ranks_dir)
    single_2, initial = _train(dataset_path, single_dir, "dataloader.batch_size=8")

    # The copy's second epoch on two ranks of 4 (another world size than the checkpoint's).
    output = run(torchrun(2, *tiny_overrides(dataset_path), *COMMON, "dataloader.batch_size=4",
                          f"hydra.run.dir={ranks_dir}"))
    assert output.count("Resuming from") == 1 and "(epoch 1," in output, "rank 0 reports"
    ranks_2 = load_checkpoint(ranks_dir / "checkpoints" / "latest.ckpt").state
    assert_trained_alike(ranks_2, single_2, initial)
    for got, want in zip(ranks_2["optimizer"]["state"].values(),
                         single_2["optimizer"]["state"].values(), strict=True):
        assert got["step"].item() == want["step"].item() == 4

    # Rank 0 alone logged: every step once, the global batch's loss, the same evaluation.
    ranks_log, single_log = _log(ranks_dir), _log(single_dir)
    assert [r["global_step"] for r in ranks_log] == list(range(6))
    for got, want in zip(ranks_log[3:], single_log[3:], strict=True):
        assert got.keys() == want.keys()
        for key in ("train_loss", "lr", "val_loss", "train_action_mse_error", "val_chunk_error"):
            if key in want:
                assert got[key] == pytest.approx(want[key], rel=1e-4), key
