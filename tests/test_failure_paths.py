"""python -m diffpour.analysis.failure_paths: each failed trial's kept path, plotted."""

import json

import cv2

from diffpour.analysis.failure_paths import main


def _trial(seed, mode, poses=None):
    failure = None
    if mode != "none":
        failure = {"failure_mode": mode, "stage": "before_tilt", "step": len(poses or [0]) - 1,
                   "reached": {"right_grasp": 1}}
        if poses is not None:
            failure["poses"] = poses
    return {"seed": seed, "failure_mode": mode, "failure": failure}


def test_the_failed_trials_paths_are_plotted_one_row_each(tmp_path, capsys):
    path = [[step, 2.0 * step, 0.2 - 0.01 * step, 0.3, 80] for step in range(20)]
    log = {"trials": [_trial(1, "timeout", path), _trial(2, "none"),
                      _trial(3, "container_collision", path[:8])]}
    log_path = tmp_path / "eval_log.json"
    log_path.write_text(json.dumps(log))
    assert main([str(log_path)]) == 0
    assert "2 failed trials" in capsys.readouterr().out
    image = cv2.imread(str(tmp_path / "failure_paths.png"))
    one_row = tmp_path / "one.png"
    log["trials"] = log["trials"][:1]
    log_path.write_text(json.dumps(log))
    assert main([str(log_path), f"out={one_row}"]) == 0
    assert image.shape[0] > 1.5 * cv2.imread(str(one_row)).shape[0]  # a row per failed trial


def test_a_log_without_kept_poses_names_the_option(tmp_path, capsys):
    log_path = tmp_path / "eval_log.json"
    log_path.write_text(json.dumps({"trials": [_trial(7, "spillage")]}))
    assert main([str(log_path)]) == 2
    assert "keep_failure_poses=true" in capsys.readouterr().err
    log_path.write_text(json.dumps({"trials": [_trial(8, "none")]}))
    assert main([str(log_path)]) == 2
    assert "no failed trial" in capsys.readouterr().err
    assert not (tmp_path / "failure_paths.png").exists()
