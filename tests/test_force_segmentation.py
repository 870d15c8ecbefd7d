"""Key-event segmentation from joint torques (single-joint, multi-joint and from the pour's
progress), and its CLI."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.force import segment_progress
from diffpour.force.ground_truth import event_time_errors, ground_truth_events, resolve_phase_ids
from diffpour.force.progress import PourProgress
from diffpour.force.segment_dataset import run_segmentation
from diffpour.force.segment_progress import events_from_progress, motion_starts
from diffpour.force.segmentation import (
    EVENT_NAMES,
    SegmentationConfig,
    config_dict,
    detect_key_events,
    detect_key_events_multi_joint,
    phase_labels_from_events,
    segment_episode,
)

REPO = Path(__file__).resolve().parents[1]
DT = 0.1


def bump(t, centre, width, height):
    return height * np.exp(-0.5 * ((t - centre) / width) ** 2)


def pouring_episode(rng, onset=3.0, pour_start=11.0, pour_end=19.0, length=26.0, noise=0.03):
    """An episode whose joint torques carry a transient at each key event (as the thesis's
    joint 7 does), a slow gravity drift, sensor noise, and phase labels
    0 idle, 1 transport, 2 pour, 3 return."""
    t = np.arange(0.0, length, DT)
    torque = np.zeros((len(t), 14))
    drift = 0.4 * np.sin(t / 6.0)
    events = (onset, pour_start, pour_end)
    heights = (0.9, -1.3, 1.1)
    for j in range(7):
        gain = (0.2, 8.0, 1.0, 4.0, 0.5, 1.5, 1.0)[j]
        torque[:, j] = gain * drift + rng.normal(0, noise, len(t))
        if j in (3, 5, 6):  # joints with synchronized extrema
            torque[:, j] += sum(gain * bump(t, e, 0.4, h) for e, h in zip(events, heights,
                                                                            strict=True))
    torque[:, 7:] = rng.normal(0, noise, (len(t), 7)) + 2.0  # the right arm stays still
    phase = np.searchsorted(np.array(events), t, side="right")
    return {
        "joint_torque": torque.astype(np.float32),
        "timestamp": 100.0 + t,  # timestamps need not start at zero
        "phase": phase.astype(np.int64),
        "robot_state": np.zeros((len(t), 16), dtype=np.float32),
        "action": np.zeros((len(t), 16), dtype=np.float32),
    }, np.array(events)


def test_single_joint_detector_finds_the_three_events():
    rng = np.random.default_rng(0)
    for _ in range(5):
        true_times = np.sort(rng.uniform(2, 24, 3))
        while np.diff(true_times).min() < 3:
            true_times = np.sort(rng.uniform(2, 24, 3))
        episode, _ = pouring_episode(rng, *true_times)
        seg = segment_episode(episode, SegmentationConfig())
        assert seg.events.names == EVENT_NAMES
        assert np.all(seg.events.found)
        np.testing.assert_allclose(seg.events.times, true_times, atol=0.25)
        # phase labels change exactly at the events
        assert np.array_equal(np.flatnonzero(np.diff(seg.phase_labels)) + 1, seg.events.indices)
        record = seg.to_dict()
        assert [p["phase"] for p in record["phases"]] == ["before_motion", "transport",
                                                          "pouring", "after_pour"]


def test_selection_and_timing_options():
    t = np.arange(0, 25, DT)
    x = (bump(t, 3.0, 0.4, 0.3) + bump(t, 10.0, 0.4, 1.5) + bump(t, 14.0, 0.4, 0.8)
         + bump(t, 18.0, 0.4, 1.2))
    thesis = detect_key_events(x, t, SegmentationConfig(smoothing="none", polarity="max"))
    np.testing.assert_allclose(thesis.times, [10.0, 14.0, 18.0], atol=1e-9)
    onset_first = SegmentationConfig(smoothing="none", polarity="max",
                                     selection="first_then_prominence")
    np.testing.assert_allclose(detect_key_events(x, t, onset_first).times, [3.0, 10.0, 18.0],
                               atol=1e-9)
    # rise timing: where the flank crosses half the prominence (sigma * sqrt(2 ln 2) early)
    rise = SegmentationConfig(smoothing="none", polarity="max", selection="first_then_prominence",
                              timing="rise")
    expected = np.array([3.0, 10.0, 18.0]) - 0.4 * np.sqrt(2 * np.log(2))
    np.testing.assert_allclose(detect_key_events(x, t, rise).times, expected, atol=DT)


def test_multi_joint_detector_uses_synchronized_extrema():
    rng = np.random.default_rng(1)
    episode, true_times = pouring_episode(rng)
    # a large lone extremum on joint 1 only: the single-joint detector on joint 1 takes it,
    # the multi-joint one does not, because no other joint shares it
    t = episode["timestamp"] - episode["timestamp"][0]
    episode["joint_torque"][:, 0] += bump(t, 7.0, 0.4, 3.0)
    cfg = SegmentationConfig(min_joints=2)
    single_j1 = segment_episode(episode, SegmentationConfig(joint=1))
    assert np.nanmin(np.abs(single_j1.events.times - 7.0)) < 0.3
    multi = segment_episode(episode, cfg, method="multi_joint")
    np.testing.assert_allclose(multi.events.times, true_times, atol=0.25)
    assert all(set(j) >= {4, 6, 7} for j in multi.events.joints)
    assert "joints" in multi.to_dict()["events"]["pour_start"]


def test_missing_events_are_reported_not_invented():
    t = np.arange(0, 20, DT)
    flat = 1.0 + 0.001 * np.sin(t)
    events = detect_key_events(flat, t)
    assert not events.found.any() and np.isnan(events.times).all()
    one = flat + bump(t, 10.0, 0.4, 2.0)
    events = detect_key_events(one, t)
    assert events.found.sum() == 1 and abs(events.times[0] - 10.0) < 0.2
    assert events.to_dict()["pour_start"]["index"] is None
    multi = detect_key_events_multi_joint(np.stack([one, flat], axis=1), t,
                                          SegmentationConfig(min_joints=2))
    assert not multi.found.any()
    assert np.array_equal(phase_labels_from_events(np.array([5, -1, -1]), 8),
                          [0, 0, 0, 0, 0, 1, 1, 1])


def test_ground_truth_and_errors_from_phase_labels():
    phase = np.array([0, 0, 1, 1, 2, 2, 2, 3, 3])
    truth = ground_truth_events(phase, np.arange(9) * 0.5, idle_phases=[0], pour_phases=[2])
    assert truth.indices.tolist() == [2, 4, 7]
    assert truth.times.tolist() == [1.0, 2.0, 3.5]
    detected = detect_key_events(np.zeros(9))
    assert np.isnan(event_time_errors(detected, truth)).all()
    assert resolve_phase_ids(["pour", 3], ["idle", "reach", "pour", "return"]) == [2, 3]
    with pytest.raises(ValueError, match="not among the dataset's phase names"):
        resolve_phase_ids(["tilt"], ["idle", "pour"])


def test_config_is_validated():
    with pytest.raises(ValueError, match="arm must be one of"):
        SegmentationConfig(arm="middle")
    with pytest.raises(ValueError, match="joint must be in 1..7"):
        SegmentationConfig(joint=8)
    with pytest.raises(ValueError, match="'smoothing' must be one of"):
        SegmentationConfig(smoothing="median")
    with pytest.raises(ValueError, match=r"unknown segmentation config keys \['prominance'\]"):
        SegmentationConfig.from_mapping({"prominance": 0.2})
    with pytest.raises(ValueError, match=r"'joint_torque' must be \(T, 14\)"):
        segment_episode({"joint_torque": np.zeros((10, 7))})
    # the repository's config holds only the detector's keys, every one of them
    cfg = OmegaConf.load(REPO / "conf" / "segment.yaml")
    assert set(cfg.segmentation) == set(config_dict(SegmentationConfig()))
    SegmentationConfig.from_mapping(OmegaConf.to_container(cfg.segmentation))


def write_dataset(path, n_episodes=3, seed=0):
    rng = np.random.default_rng(seed)
    rb = ReplayBuffer.create(path)
    truths = []
    for _ in range(n_episodes):
        times = np.array([2.5, 10.0, 18.0]) + rng.uniform(-1, 1, 3)
        episode, true_times = pouring_episode(rng, *times)
        rb.add_episode(episode)
        truths.append(true_times)
    rb.attrs["phase_names"] = ["idle", "transport", "pour", "return"]
    return np.array(truths)


def test_cli_writes_events_and_plots(tmp_path):
    dataset = tmp_path / "demo.zarr"
    truths = write_dataset(dataset)
    cfg = OmegaConf.load(REPO / "conf" / "segment.yaml")
    cfg.dataset = str(dataset)
    cfg.ground_truth = {"idle_phases": ["idle"], "pour_phases": ["pour"]}
    cfg.method = "joint"
    cfg.segmentation.timing = "peak"  # the test episodes' events sit at their extrema
    summary = run_segmentation(cfg, tmp_path / "out")
    assert len(summary["episodes"]) == 3
    for i, true_times in enumerate(truths):
        record = json.loads((tmp_path / "out" / "events" / f"episode_{i:04d}.json").read_text())
        times = [record["events"][n]["time"] for n in EVENT_NAMES]
        np.testing.assert_allclose(times, true_times, atol=0.25)
        assert record["ground_truth"]["pour_start"]["time"] == pytest.approx(
            np.ceil(true_times[1] / DT - 1e-9) * DT, abs=1e-6)
        assert max(record["error_s"].values()) < 0.25
        png = tmp_path / "out" / "plots" / f"episode_{i:04d}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stats = summary["event_time_error"]["pour_end"]
    assert stats["n_found"] == 3 and stats["median_s"] < 0.25


@pytest.mark.slow
def test_cli_entry_point_runs_through_hydra(tmp_path):
    dataset = tmp_path / "demo.zarr"
    write_dataset(dataset, n_episodes=1)
    out = tmp_path / "hydra_out"
    result = subprocess.run(
        [sys.executable, "-m", "diffpour.force.segment_dataset", f"dataset={dataset}",
         f"output_dir={out}", "method=multi_joint", "episodes=[0]", "segmentation.timing=peak",
         "ground_truth.idle_phases=[idle]", "ground_truth.pour_phases=[pour]"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads((out / "events.json").read_text())
    assert summary["method"] == "multi_joint" and len(summary["episodes"]) == 1
    assert (out / "plots" / "episode_0000.png").exists()
    assert "pour_start: median error" in result.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "diffpour.force.segment_dataset",
         f"dataset={tmp_path / 'missing.zarr'}", f"output_dir={out}"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "missing.zarr does not exist" in bad.stderr


def rests_and_moves(t, moves):
    """Left-arm joint positions (T, 7): at rest except during each (start, stop) [s]."""
    q = np.zeros((len(t), 7))
    for start, stop in moves:
        q += np.clip((t - start) / (stop - start), 0, 1)[:, None] * 0.3
    return q


# reach (onset), approach, tilt (pour start), upright (pour end), as the scripted expert does
MOVES = [(3.0, 6.0), (7.0, 9.0), (10.0, 13.0), (17.0, 20.0)]


def poured_fraction(t, flow=11.5, empty=15.0):
    return np.clip((t - flow) / (empty - flow), 0, 1)


def test_progress_events_from_the_fraction_and_the_arms_rests():
    t = np.arange(0.0, 24.0, DT)
    q = rests_and_moves(t, MOVES)
    cfg = SegmentationConfig()
    starts = motion_starts(q, t, cfg.rest_speed, 3)
    np.testing.assert_allclose(t[starts], [3.0, 7.0, 10.0, 17.0], atol=1e-9)
    events = events_from_progress(q, poured_fraction(t), t, cfg)
    np.testing.assert_allclose(t[events], [3.0, 10.0, 17.0], atol=1e-9)
    # no flow: the pour's events are missing, not invented
    assert events_from_progress(q, np.zeros(len(t)), t, cfg).tolist()[1:] == [-1, -1]
    # a pour that never ends in a rest and a start from it: no pour end
    still_pouring = rests_and_moves(t, MOVES[:3])
    assert events_from_progress(still_pouring, poured_fraction(t), t, cfg)[2] == -1


def test_the_config_switch_picks_the_progress_detector(tmp_path, monkeypatch):
    dataset = tmp_path / "demo.zarr"
    rb = ReplayBuffer.create(dataset)
    t = np.arange(0.0, 24.0, DT)
    episode, _ = pouring_episode(np.random.default_rng(0), length=24.0)
    episode["robot_state"][:, :7] = rests_and_moves(t, MOVES)
    rb.add_episode(episode)
    rb.attrs["phase_names"] = ["idle", "transport", "pour", "return"]
    seen = {}

    def fake_progress(episode, cfg=None, model=None):  # the tracker, tested on its own
        seen["cfg"] = cfg
        n = len(episode["joint_torque"])
        return PourProgress(np.zeros((n, 2)), np.zeros((n, 2), bool), poured_fraction(t),
                            np.full(n, np.nan), np.zeros((n, 14)), 0.2, None)

    monkeypatch.setattr(segment_progress, "pour_progress", fake_progress)
    cfg = OmegaConf.load(REPO / "conf" / "segment.yaml")
    assert cfg.method == "progress"  # the default
    cfg.dataset, cfg.plot = str(dataset), True
    cfg.ground_truth = {"idle_phases": ["idle"], "pour_phases": ["pour"]}
    summary = run_segmentation(cfg, tmp_path / "out")
    times = [summary["episodes"][0]["events"][n]["time"] for n in EVENT_NAMES]
    np.testing.assert_allclose(times, [3.0, 10.0, 17.0], atol=1e-6)
    assert seen["cfg"].control_hz == cfg.progress.control_hz  # the config's progress block
    assert (tmp_path / "out" / "plots" / "episode_0000.png").exists()
    cfg.method = "torque"
    with pytest.raises(ValueError, match="segment config 'method' must be one of"):
        run_segmentation(cfg, tmp_path / "out")
    with pytest.raises(ValueError, match="'end_fraction' must be in"):
        SegmentationConfig(end_fraction=0.0)
