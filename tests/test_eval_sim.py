"""Evaluation in the simulator: rollouts of a trained checkpoint and the ablation report.

The checkpoints are trained on a small store in the kuka_pouring schema at the simulator's
camera size (the observation keys and shapes are the same), so the rollouts exercise the
real MuJoCo task while training stays seconds long.
"""

import json

import cv2
import pytest
from helpers import run_script

from diffpour.sim.subtasks import FAILURES

pytestmark = pytest.mark.slow  # trains a sweep, then rolls it out in the simulator

VARIANTS = ("single_view", "multi_view", "multi_view_torque")
SIM_EVAL = ["task=sim_pouring", "task.image_shape=[3,48,64]", "task.eval_runner.max_steps=24",
            "task.eval_runner.n_videos=2"]


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory, synthetic_store):
    data = synthetic_store(seed=3, n_episodes=3, episode_length=20)
    sweep = tmp_path_factory.mktemp("sweep")
    run_script("train.py", "-m", "obs=" + ",".join(VARIANTS), "task=kuka_pouring",
               "+experiment=tiny", f"task.dataset_path={data}", f"hydra.sweep.dir={sweep}",
               "training.num_epochs=1", timeout=300)
    return sweep


def _checkpoint(sweep, variant):
    (run,) = [p for p in sweep.iterdir() if f"obs-{variant}__" in p.name + "__"]
    return run / "checkpoints" / "latest.ckpt"


def test_eval_rolls_out_a_checkpoint_and_writes_log_table_and_videos(sweep_dir, tmp_path):
    out = tmp_path / "eval"
    proc = run_script("eval.py", f"checkpoint={_checkpoint(sweep_dir, 'multi_view_torque')}",
                      f"output_dir={out}", "n_trials=2", *SIM_EVAL,
                      "task.eval_runner.keep_failure_poses=true", timeout=300)
    log = json.loads((out / "eval_log.json").read_text())
    assert log["n_trials"] == 2 and len(log["trials"]) == 2
    seeds = [t["seed"] for t in log["trials"]]
    assert len(set(seeds)) == 2 and min(seeds) >= 1_000_000  # evaluation seeds, not training
    for trial in log["trials"]:
        assert {"right_grasp", "left_grasp", "start_pouring", "success"} <= set(trial)
        assert trial["failure_mode"] in {"none", "timeout", *FAILURES}
        if trial["failure_mode"] == "none":
            assert trial["failure"] is None
        else:  # the scene where it fired, or the last one of a timeout
            assert trial["failure"]["failure_mode"] == trial["failure_mode"]
            assert trial["failure"]["step"] < trial["steps"]
            # Every step's pose up to the record's (keep_failure_poses).
            poses = trial["failure"]["poses"]
            assert [row[0] for row in poses] == list(range(trial["failure"]["step"] + 1))
        if trial["failure_mode"] == "timeout":  # how long it had stood, over each chunk
            assert 1 <= trial["failure"]["still_steps"] <= trial["steps"]
            assert set(trial["failure"]["moved_last_100_steps"]) == {
                "tilt_deg", "mouth_above_rim", "mouth_axis_distance"}
        assert 0 < trial["steps"] <= 24
        # One inference per executed chunk of n_action_steps (6) control steps.
        assert len(trial["inference_latency_s"]) == -(-trial["steps"] // 6)
        assert all(latency > 0 for latency in trial["inference_latency_s"])
    table = (out / "subtask_table.md").read_text()
    assert "Right Grasp (Empty)" in table and "| 2 |" in table
    assert "Right Grasp (Empty)" in proc.stdout + proc.stderr
    videos = sorted((out / "videos").glob("*.mp4"))
    assert len(videos) == 2
    capture = cv2.VideoCapture(str(videos[0]))
    ok, frame = capture.read()
    assert ok and frame.shape[:2] == (48, 3 * 64)  # three camera views side by side


def test_n_trials_is_refused_for_an_offline_task(sweep_dir, tmp_path):
    proc = run_script("eval.py", f"checkpoint={_checkpoint(sweep_dir, 'single_view')}",
                      f"output_dir={tmp_path}", "n_trials=3", timeout=120, check=False)
    assert proc.returncode != 0
    assert "n_trials=3 applies to simulation rollouts" in proc.stderr


def test_sampling_with_another_prediction_type_than_the_weights_learnt_is_refused(
    sweep_dir, tmp_path
):
    checkpoint = _checkpoint(sweep_dir, VARIANTS[0])
    proc = run_script("eval.py", f"checkpoint={checkpoint}", f"output_dir={tmp_path}",
                      "policy.noise_scheduler.prediction_type=sample", timeout=120, check=False)
    assert proc.returncode != 0
    assert "'prediction_type': 'epsilon'" in proc.stderr
    assert "'prediction_type': 'sample'" in proc.stderr
    assert not (tmp_path / "eval_log.json").exists()


def test_sweep_evaluation_writes_one_row_per_variant(sweep_dir):
    # Sampling with DDIM in a few steps: the sampler is swapped at evaluation time.
    run_script("eval.py", f"sweep_dir={sweep_dir}", "n_trials=1", "task.eval_runner.n_videos=0",
               "noise_scheduler=ddim", "policy.num_inference_steps=3", *SIM_EVAL[:3],
               timeout=300)
    (report_dir,) = [p for p in sweep_dir.iterdir() if p.name.startswith("eval_")]
    table = (report_dir / "ablation_table.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| obs-")]
    assert len(rows) == 2 * len(VARIANTS)  # subtask rows and failure-mode rows
    for variant in VARIANTS:
        assert any(row.startswith(f"| obs-{variant}") for row in rows)
    summary = json.loads((report_dir / "ablation.json").read_text())
    assert all(entry["n_trials"] == 1 for entry in summary.values())
    assert (report_dir / "ablation_subtasks.png").stat().st_size > 1000
    # Each run keeps its own evaluation next to its checkpoints.
    for variant in VARIANTS:
        run = _checkpoint(sweep_dir, variant).parent.parent
        assert (run / report_dir.name / "eval_log.json").is_file()
        config = (run / report_dir.name / "eval_config.yaml").read_text()
        assert "diffusers.DDIMScheduler" in config and "num_inference_steps: 3" in config


def test_rollouts_feed_residual_torque_to_a_policy_trained_on_it(tmp_path):
    import numpy as np

    from diffpour.env_runner.sim_pouring_runner import SimPouringRunner
    from diffpour.sim.pouring_env import PouringEnv

    env = PouringEnv(image_size=(24, 32))
    obs = env.reset(seed=5)
    env.close()
    shape_meta = {"obs": {"robot_state": {"shape": [16]}, "joint_torque": {"shape": [14]}},
                  "action": {"shape": [16]}}
    runner = SimPouringRunner(tmp_path, shape_meta, n_obs_steps=2, n_action_steps=2,
                              torque_representation="residual")
    seen = runner._observe(obs)
    # At rest the raw torque is mostly the arms' own weight; the residual removes it.
    assert np.abs(obs["joint_torque"]).max() > 10.0
    assert np.abs(seen["joint_torque"]).max() < 0.5
    assert np.array_equal(seen["robot_state"], obs["robot_state"])
    with pytest.raises(ValueError, match="torque_representation"):
        SimPouringRunner(tmp_path, shape_meta, 2, 2, torque_representation="filtered")
