"""The submitit launcher: hydra/launcher=slurm's settings, and a sweep through submitit's
local executor whose job trains on two ranks (as a Slurm job with two GPUs would)."""

import hydra
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from launch_helpers import (
    REPO,
    evaluate_sweep,
    read_log,
    run,
    tiny_overrides,
    train_in_process,
    train_py,
)

from diffpour.analysis.ablation_report import find_sweep_runs
from diffpour.dataset.synthetic import write_synthetic_pouring_dataset


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "pouring.zarr"
    return write_synthetic_pouring_dataset(path, n_episodes=4, episode_length=24,
                                           image_shape=(48, 64), seed=17)


def test_slurm_launcher_takes_partition_gpus_time_and_memory_from_the_config(tmp_path):
    GlobalHydra.instance().clear()  # in case another test left Hydra initialised
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose(config_name="train_diffusion_unet_hybrid", return_hydra_config=True,
                      overrides=["hydra/launcher=slurm", "hydra.launcher.partition=gpu",
                                 "hydra.launcher.gpus_per_node=4", "hydra.launcher.mem_gb=200",
                                 f"hydra.sweep.dir={tmp_path}"])
    launcher = hydra.utils.instantiate(cfg.hydra.launcher)
    assert type(launcher).__name__ == "SlurmLauncher"
    params = launcher.params
    assert (params["partition"], params["gpus_per_node"], params["mem_gb"]) == ("gpu", 4, 200)
    assert params["tasks_per_node"] == 4, "one training process per GPU"
    assert (params["timeout_min"], params["cpus_per_task"], params["nodes"]) == (1440, 8, 1)
    assert params["submitit_folder"] == f"{tmp_path}/.submitit/%j"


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
