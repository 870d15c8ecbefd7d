"""`python -m diffpour.dataset.view`: videos of real stores read back with OpenCV, the cursor's
place against the time axis, the cameras' pixels, and the errors of bad requests."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset import view
from diffpour.dataset.synthetic import make_synthetic_episode

LENGTHS = (23, 31)
IMAGE = (48, 64)
CAMERAS = ("camera_0", "camera_1", "camera_2")
PHASES = ["RIGHT_REACH", "RIGHT_GRASP", "POUR", "DONE"]


def _write_store(path, phase=True, timestamp=True, seed=3):
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer.create(path)
    for n in LENGTHS:
        episode = make_synthetic_episode(rng, n, IMAGE, CAMERAS)
        if phase:  # the simulator's int32 phase, stepping through the recorded names
            episode["phase"] = (np.arange(n) * len(PHASES) // n).astype(np.int32)
        if not timestamp:
            del episode["timestamp"]
        buffer.add_episode(episode)
    if phase:
        buffer.attrs["phase_names"] = PHASES
    return path


def _read_video(path):
    capture = cv2.VideoCapture(str(path))
    fps = capture.get(cv2.CAP_PROP_FPS)
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return np.stack(frames), fps


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return _write_store(tmp_path_factory.mktemp("view") / "sim_like.zarr")


@pytest.fixture(scope="module")
def video(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("video") / "episode1.mp4"
    written = view.write_episode_video(store, 1, out=out)
    frames, fps = _read_video(out)
    return written, frames, fps


def test_one_frame_a_step_at_the_store_rate(video):
    written, frames, fps = video
    assert written["frames"] == LENGTHS[1] == len(frames)
    assert fps == pytest.approx(10.0)  # from data/timestamp
    # Cameras scaled up to the minimum width; a header, the camera row, four panels
    # (left and right torques, grippers, phase) and the time axis under them.
    scale = view.MIN_WIDTH / (len(CAMERAS) * IMAGE[1])
    plots = 4 * view.PANEL_HEIGHT + view.AXIS_HEIGHT + view.TOP_MARGIN
    height = view.HEADER_HEIGHT + round(IMAGE[0] * scale) + plots
    assert frames.shape[1:] == (written["height"], written["width"], 3)
    assert (written["width"], written["height"]) == (view.MIN_WIDTH, height + height % 2)


def test_the_cursor_follows_the_time_axis(video, store):
    written, frames, _ = video
    top = view.HEADER_HEIGHT + round(IMAGE[0] * view.MIN_WIDTH / (len(CAMERAS) * IMAGE[1]))
    plots = frames[:, top:].astype(np.int16)
    assert np.abs(plots[-1] - plots[0]).mean() > 0.5  # the plot area changes
    assert np.abs(plots[1] - plots[0]).max() > 100
    # The cursor is a dark column spanning the panels: the column that darkened most since
    # the first frame (whose cursor lies on the axes' left spine) in the panels under the
    # first (whose title row carries the step text).
    area = plots[:, view.TOP_MARGIN + view.PANEL_HEIGHT : -view.AXIS_HEIGHT].sum(axis=-1)
    share = (area < 3 * 80).mean(axis=1)  # (T, W) dark share of every column
    steps = np.arange(2, len(frames) - 2)  # not on the axes' spines
    columns = np.array([np.argmax(share[k] - share[0]) for k in steps])
    assert (share[steps, columns] - share[0, columns] > 0.6).all()
    t = ReplayBuffer.open(store)["timestamp"][LENGTHS[0]:]
    t = t[steps] - t[0]
    slope, offset = np.polyfit(t, columns, 1)
    assert np.abs(columns - (slope * t + offset)).max() <= 1.5  # linear in the timestamps
    assert slope > 0


def test_the_cameras_are_the_stored_images(video, store):
    written, frames, _ = video
    buffer = ReplayBuffer.open(store)
    width = written["width"] // len(CAMERAS)
    height = round(IMAGE[0] * written["width"] / (len(CAMERAS) * IMAGE[1]))
    for step in (0, 17, LENGTHS[1] - 1):
        for c, key in enumerate(CAMERAS):
            stored = buffer[key][LENGTHS[0] + step].astype(np.float64)  # RGB
            shown = frames[step, view.HEADER_HEIGHT : view.HEADER_HEIGHT + height,
                           c * width : (c + 1) * width, ::-1]  # BGR -> RGB
            shown = cv2.resize(shown, IMAGE[::-1], interpolation=cv2.INTER_AREA)
            assert np.abs(shown.mean(axis=(0, 1)) - stored.mean(axis=(0, 1))).max() < 4
            assert np.abs(shown - stored).mean() < 8, (step, key)
            other = buffer[key][LENGTHS[0] + (step + 11) % LENGTHS[1]]
            assert np.abs(shown - stored).mean() < np.abs(shown - other).mean()


def test_command_line_with_options_and_a_store_without_phase_or_clock(tmp_path):
    plain = _write_store(tmp_path / "real.zarr", phase=False, timestamp=False)
    result = subprocess.run(
        [sys.executable, "-m", "diffpour.dataset.view", str(plain), "episode=0",
         "cameras=camera_2,camera_0"],
        cwd=tmp_path, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stderr
    out = tmp_path / "real_episode0.mp4"  # the default name, in the working directory
    assert result.stdout.startswith(f"wrote {out.name}: {LENGTHS[0]} frames, ")
    assert "records no rate; 10 fps" in result.stderr
    frames, fps = _read_video(out)
    assert len(frames) == LENGTHS[0] and fps == pytest.approx(10.0)
    height = view.HEADER_HEIGHT + round(IMAGE[0] * view.MIN_WIDTH / (2 * IMAGE[1]))
    plots = 3 * view.PANEL_HEIGHT + view.AXIS_HEIGHT + view.TOP_MARGIN  # no phase panel
    assert frames.shape[1:3] == (height + plots + (height + plots) % 2, view.MIN_WIDTH)
    stored = ReplayBuffer.open(plain)["camera_2"][0].astype(np.float64)
    left = frames[0, view.HEADER_HEIGHT : height, : view.MIN_WIDTH // 2, ::-1]
    assert np.abs(left.mean(axis=(0, 1)) - stored.mean(axis=(0, 1))).max() < 4  # camera_2 first

    assert view.main([str(plain), "episode=-1", f"out={tmp_path / 'fast.mp4'}", "fps=25"]) == 0
    frames, fps = _read_video(tmp_path / "fast.mp4")
    assert len(frames) == LENGTHS[1] and fps == pytest.approx(25.0)


def _no_camera_store(path):
    buffer = ReplayBuffer.create(path)
    buffer.add_episode({"robot_state": np.zeros((5, 16), np.float32)})
    return path


@pytest.mark.parametrize("case, message", [
    (["episode=2"], "episode 2 out of range, the store has 2 episodes (0-1)"),
    (["episode=-3"], "episode -3 out of range, the store has 2 episodes"),
    (["episode=0", "cameras=camera_9"], "no data key 'camera_9'; cameras: ['camera_0', "),
    (["episode=0", "cameras=phase"], "data/phase is not a camera array"),
    ([], "give the episode: episode=N"),
    (["episode=one"], "episode must be an integer, found 'one'"),
    (["episode=0", "speed=2"], "unknown option 'speed'; options: episode, out, cameras, fps"),
    (["episode=0", "fps=0"], "fps must be a positive number"),
    (["episode=0", "out=missing/dir/x.mp4"], "no directory missing/dir"),
    ("missing", "missing.zarr: no zarr store there"),
    ("no_camera", "no camera array (uint8 T x H x W x C); keys: ['robot_state']"),
], ids=["past_the_end", "before_the_start", "missing_camera", "not_a_camera", "no_episode",
        "bad_episode", "unknown_option", "bad_fps", "no_directory", "no_store", "no_camera"])
def test_bad_requests_exit_2_with_one_line_and_write_nothing(
    store, tmp_path, monkeypatch, capsys, case, message
):
    monkeypatch.chdir(tmp_path)
    if case == "missing":
        argv = [str(tmp_path / "missing.zarr"), "episode=0"]
    elif case == "no_camera":
        argv = [str(_no_camera_store(tmp_path / "low_dim.zarr")), "episode=0"]
    else:
        argv = [str(store), *case]
    assert view.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("view: error: ") and message in err, err
    assert len(err.strip().splitlines()) == 1
    assert not list(tmp_path.rglob("*.mp4"))


def test_no_traceback_from_the_command_line(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "diffpour.dataset.view", str(tmp_path / "x.zarr"), "episode=0"],
        cwd=tmp_path, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert result.stderr == f"view: error: {tmp_path / 'x.zarr'}: no zarr store there\n"
    assert not list(tmp_path.iterdir())
