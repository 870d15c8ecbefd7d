"""hydra/launcher=local_parallel: a sweep's jobs run side by side, eval.py reads the sweep."""

import pytest
from launch_helpers import evaluate_sweep, read_log, run, tiny_overrides, train_py

from diffpour.analysis.ablation_report import find_sweep_runs

pytestmark = pytest.mark.slow  # a sweep of trainings


@pytest.fixture(scope="module")
def dataset_path(synthetic_store):
    return synthetic_store(seed=13)


def test_local_parallel_sweep_runs_its_jobs_side_by_side(tmp_path, dataset_path):
    sweep_dir = tmp_path / "sweep"
    run(train_py("-m", "hydra/launcher=local_parallel", "obs=single_view,multi_view",
                 *tiny_overrides(dataset_path), "training.num_epochs=1",
                 f"hydra.sweep.dir={sweep_dir}"))
    runs = find_sweep_runs(sweep_dir)
    assert sorted(runs) == ["obs-multi_view", "obs-single_view"]
    spans = []
    for checkpoint in runs.values():
        run_dir = checkpoint.parent.parent
        assert [r["global_step"] for r in read_log(run_dir)] == [0, 1, 2]
        # A job starts when Hydra writes its .hydra/ files and ends with its last checkpoint.
        spans.append(((run_dir / ".hydra" / "overrides.yaml").stat().st_mtime,
                      checkpoint.stat().st_mtime))
    assert max(start for start, _ in spans) < min(end for _, end in spans), (
        f"the jobs ran one after the other: {spans}")

    table = evaluate_sweep(sweep_dir)
    assert "obs-single_view" in table and "obs-multi_view" in table
