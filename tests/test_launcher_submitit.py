"""The submitit launcher: hydra/launcher=slurm's settings, and a sweep through submitit's
local executor whose job trains on two ranks (as a Slurm job with two GPUs would)."""

import hydra
import pytest
from helpers import TRAIN_CONFIG, compose_config
from launch_helpers import (
    evaluate_sweep,
    read_log,
    run,
    tiny_overrides,
    train_in_process,
    train_py,
)

from diffpour.analysis.ablation_report import find_sweep_runs


@pytest.fixture(scope="module")
def dataset_path(synthetic_store):
    return synthetic_store(seed=17)


def test_slurm_launcher_takes_partition_gpus_time_and_memory_from_the_config(tmp_path):
    cfg = compose_config(TRAIN_CONFIG, "hydra/launcher=slurm", "hydra.launcher.partition=gpu",
                         "hydra.launcher.gpus_per_node=4", "hydra.launcher.mem_gb=200",
                         f"hydra.sweep.dir={tmp_path}", return_hydra_config=True)
    launcher = hydra.utils.instantiate(cfg.hydra.launcher)
    assert type(launcher).__name__ == "SlurmLauncher"
    params = launcher.params
    assert (params["partition"], params["gpus_per_node"], params["mem_gb"]) == ("gpu", 4, 200)
    assert params["tasks_per_node"] == 4, "one training process per GPU"
    assert (params["timeout_min"], params["cpus_per_task"], params["nodes"]) == (1440, 8, 1)
    assert params["submitit_folder"] == f"{tmp_path}/.submitit/%j"


@pytest.mark.slow
def test_submitit_local_sweep_job_trains_on_two_ranks(tmp_path, dataset_path):
    sweep_dir = tmp_path / "sweep"
    job = [*tiny_overrides(dataset_path), "obs=single_view", "training.num_epochs=1"]
    run(train_py("-m", "hydra/launcher=submitit_local", "hydra.launcher.tasks_per_node=2",
                 "hydra.launcher.timeout_min=10", *job, "dataloader.batch_size=4",
                 f"hydra.sweep.dir={sweep_dir}"), timeout=300)
    runs = find_sweep_runs(sweep_dir)
    assert len(runs) == 1
    run_dir = next(iter(runs.values())).parent.parent
    assert len(list(sweep_dir.glob(".submitit/*/*_1_log.err"))) == 1, "the job's second task"
    log = read_log(run_dir)
    assert [r["global_step"] for r in log] == [0, 1, 2], "rank 0 alone logs"
    # Two tasks of 4 samples train as one process on batches of 8.
    train_in_process(tmp_path / "single", *job, "dataloader.batch_size=8")
    single = read_log(tmp_path / "single")
    for got, want in zip(log, single, strict=True):
        assert got["train_loss"] == pytest.approx(want["train_loss"], rel=1e-4)

    assert run_dir.name in evaluate_sweep(sweep_dir)  # one run: labelled by its directory
