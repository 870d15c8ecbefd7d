"""LeRobot v3 export and import on real stores and real parquet/mp4 files: the layout, the
statistics and the decoded frames of an export read back with pyarrow and PyAV, a store
through export and import, an ALOHA-style dataset imported with a mapping, the refusals, and
(in a separate interpreter with ``lerobot``, DIFFPOUR_LEROBOT_PYTHON) lerobot's own loader."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")

from diffpour.common.replay_buffer import ReplayBuffer  # noqa: E402
from diffpour.dataset.lerobot_export import export_lerobot  # noqa: E402
from diffpour.dataset.lerobot_export import main as export_main  # noqa: E402
from diffpour.dataset.lerobot_format import LeRobotFormatError, read_info  # noqa: E402
from diffpour.dataset.lerobot_import import import_lerobot, load_mapping  # noqa: E402
from diffpour.dataset.lerobot_import import main as import_main  # noqa: E402
from diffpour.dataset.synthetic import make_synthetic_episode  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CAMERAS = ("camera_0", "camera_1", "camera_2")
ALOHA_CAMERAS = ("cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist")
NAMES = {  # diffpour key -> LeRobot feature
    "action": "action", "robot_state": "observation.state",
    "joint_torque": "observation.effort", "ee_wrench": "observation.ee_wrench",
    "timestamp": "recorded_timestamp",
    **{c: f"observation.images.{c}" for c in CAMERAS},
}
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
FRAME_ERROR = 6.0  # mean absolute difference of a decoded frame [0-255], AV1/h264 at crf 30


def _frame_error(a, b) -> float:
    return float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).mean())


def _decode(path):
    """Every frame of an mp4: its times [s] and (N, H, W, 3) RGB frames."""
    with av.open(str(path)) as container:
        frames = [(f.time, f.to_ndarray(format="rgb24")) for f in container.decode(video=0)]
    return np.array([t for t, _ in frames]), np.stack([f for _, f in frames])


def _fingerprint(path: Path) -> dict[str, str]:
    """Every file under ``path`` with a hash of its bytes."""
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def _run(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})


@pytest.fixture(scope="module")
def store(synthetic_store):
    return Path(synthetic_store(seed=7, n_episodes=3, episode_length=20, length_jitter=4))


@pytest.fixture(scope="module")
def exported(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "pouring"
    export_lerobot(store, out, task="pour the rice", progress=False)
    return out


# ------------------------------------------------------------------------------------ export
def test_export_writes_the_v3_layout(store, exported):
    buffer = ReplayBuffer.open(store)
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["fps"], info["total_episodes"], info["total_frames"], info["total_tasks"]) == (
        10, 3, buffer.n_steps, 1)
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == (
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    features = info["features"]
    assert list(features)[-5:] == list(BOOKKEEPING)  # LeRobot's own columns last
    assert set(features) == set(NAMES.values()) | set(BOOKKEEPING)
    for key, name in NAMES.items():
        if key in CAMERAS:
            assert features[name]["dtype"] == "video"
            assert features[name]["shape"] == [48, 64, 3]
            assert features[name]["names"] == ["height", "width", "channels"]
            assert features[name]["info"]["video.codec"] == "av1"
            assert features[name]["info"]["video.fps"] == 10
        else:
            view = buffer[key]
            assert features[name]["dtype"] == str(view.dtype)
            assert features[name]["shape"] == [view.shape[1] if view.ndim == 2 else 1]
    assert features["observation.state"]["names"][:2] == ["left_q1", "left_q2"]
    assert features["observation.state"]["names"][-1] == "right_gripper"

    data = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    assert data.num_rows == buffer.n_steps
    assert data.column_names == [n for n, f in features.items() if f["dtype"] != "video"]
    assert data.schema.field("observation.state").type == pa.list_(pa.float32(), 16)
    np.testing.assert_array_equal(data["index"].to_numpy(), np.arange(buffer.n_steps))
    episodes = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    ends = buffer.episode_ends.tolist()
    assert [e["dataset_to_index"] for e in episodes] == ends
    assert [e["dataset_from_index"] for e in episodes] == [0, *ends[:-1]]
    assert [e["length"] for e in episodes] == buffer.episode_lengths.tolist()
    assert all(e["tasks"] == ["pour the rice"] for e in episodes)
    video = "videos/observation.images.camera_1"
    assert [e[f"{video}/from_timestamp"] for e in episodes] == [0, *(np.array(ends[:-1]) / 10)]
    assert episodes[-1][f"{video}/to_timestamp"] == ends[-1] / 10
    for e in episodes:  # each episode's rows: frame_index from 0, timestamp = frame / fps
        rows = data.slice(e["dataset_from_index"], e["length"])
        np.testing.assert_array_equal(rows["frame_index"].to_numpy(), np.arange(e["length"]))
        np.testing.assert_allclose(rows["timestamp"].to_numpy(), np.arange(e["length"]) / 10,
                                   atol=1e-6)
        assert set(rows["episode_index"].to_pylist()) == {e["episode_index"]}
    tasks = pq.read_table(exported / "meta/tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "__index_level_0__": "pour the rice"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == [
        "__index_level_0__"]


def test_stats_are_those_of_the_data(store, exported):
    buffer = ReplayBuffer.open(store)
    stats = json.loads((exported / "meta/stats.json").read_text())
    assert set(stats) == set(NAMES.values()) | set(BOOKKEEPING)
    state = buffer["robot_state"][:].astype(np.float64)
    got = {k: np.array(v) for k, v in stats["observation.state"].items()}
    np.testing.assert_allclose(got["mean"], state.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(got["std"], state.std(axis=0), rtol=1e-6)
    np.testing.assert_allclose(got["min"], state.min(axis=0))
    np.testing.assert_allclose(got["q50"], np.median(state, axis=0), rtol=1e-6)
    assert got["count"].tolist() == [buffer.n_steps]
    assert np.array(stats["index"]["max"]).tolist() == [buffer.n_steps - 1]
    frames = buffer["camera_2"][:].astype(np.float64) / 255  # of the exported frames
    image = {k: np.array(v) for k, v in stats["observation.images.camera_2"].items()}
    assert image["mean"].shape == image["q99"].shape == (3, 1, 1)
    np.testing.assert_allclose(image["mean"].ravel(), frames.mean(axis=(0, 1, 2)), rtol=1e-9)
    np.testing.assert_allclose(image["std"].ravel(), frames.std(axis=(0, 1, 2)), rtol=1e-6)
    np.testing.assert_allclose(image["max"].ravel(), frames.max(axis=(0, 1, 2)))
    quantile = np.quantile(frames.reshape(-1, 3), 0.9, axis=0, method="inverted_cdf")
    np.testing.assert_allclose(image["q90"].ravel(), quantile)
    assert image["count"] == [buffer.n_steps]
    # Each episode's statistics too, in meta/episodes as LeRobot writes them.
    episodes = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet")
    first = buffer["action"][buffer.episode_slice(0)]
    np.testing.assert_allclose(episodes["stats/action/max"][0].as_py(), first.max(axis=0))


def test_videos_hold_the_frames_at_their_timestamps(store, exported):
    buffer = ReplayBuffer.open(store)
    for camera in CAMERAS:
        times, frames = _decode(exported / f"videos/observation.images.{camera}/chunk-000/"
                                           "file-000.mp4")
        np.testing.assert_allclose(times, np.arange(buffer.n_steps) / 10, atol=1e-4)
        stored = buffer[camera][:]
        errors = [_frame_error(a, b) for a, b in zip(frames, stored, strict=True)]
        assert max(errors) < FRAME_ERROR, (camera, max(errors))
        # Each frame is its own step's, not a neighbour's.
        assert _frame_error(frames[5], stored[5]) < _frame_error(frames[5], stored[9])


# ------------------------------------------------------------------------------------ import
def _assert_same_store(path_a, path_b, frame_error=FRAME_ERROR):
    a, b = ReplayBuffer.open(path_a), ReplayBuffer.open(path_b)
    assert a.keys() == b.keys()
    np.testing.assert_array_equal(a.episode_ends, b.episode_ends)
    for key in a.keys():
        assert (a[key].dtype, a[key].shape) == (b[key].dtype, b[key].shape), key
        if key in CAMERAS:  # lossy twice: the video, then the store's JPEG
            errors = [_frame_error(x, y) for x, y in zip(a[key][:], b[key][:], strict=True)]
            assert max(errors) <= frame_error, (key, max(errors))
        else:
            np.testing.assert_array_equal(a[key][:], b[key][:], err_msg=key)


def test_import_of_an_export_gives_back_the_store(store, exported, tmp_path):
    out = tmp_path / "back.zarr"
    done = import_lerobot(exported, out, progress=False)
    assert (done["episodes"], done["appended"]) == (3, False)
    _assert_same_store(store, out)
    record = ReplayBuffer.open(out).attrs["lerobot_import"][0]
    assert record["mapping"]["observation.effort"] == "joint_torque"
    assert record["mapping"]["recorded_timestamp"] == "timestamp"
    assert (record["tasks"], record["fps"], record["first_episode"]) == (["pour the rice"], 10, 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["back.zarr"]  # no leftovers


def test_round_trip_with_h264_videos_from_the_command_line(store, tmp_path):
    out = tmp_path / "h264"
    result = _run("diffpour.dataset.lerobot_export", str(store), f"out={out}", "vcodec=h264",
                  "fps=10")
    assert result.returncode == 0, result.stderr
    assert "3 episodes" in result.stdout
    info = read_info(out)
    assert info["features"]["observation.images.camera_0"]["info"]["video.codec"] == "h264"
    result = _run("diffpour.dataset.lerobot_import", str(out), f"out={tmp_path / 'back.zarr'}")
    assert result.returncode == 0, result.stderr
    _assert_same_store(store, tmp_path / "back.zarr")


def _write_aloha_style(path: Path, lengths=(14, 9)) -> dict[str, np.ndarray]:
    """An ALOHA-style LeRobot dataset at 50 fps (four cameras, 14-dim state, effort and
    action, no recorded time): a store with ALOHA's names exported. Its arrays."""
    rng = np.random.default_rng(3)
    store = path.with_suffix(".zarr")
    buffer = ReplayBuffer.create(store)
    for n in lengths:
        episode = make_synthetic_episode(rng, n, (32, 48), ALOHA_CAMERAS, include_wrench=False)
        for key in ("robot_state", "joint_torque", "action"):
            episode[key] = episode[key][:, :14]
        del episode["timestamp"]
        buffer.add_episode(episode)
    export_lerobot(store, path, fps=50, task="transfer the cube", robot_type="aloha",
                   progress=False)
    names = set(read_info(path)["features"])
    assert {"observation.images.cam_high", "observation.effort", "observation.state"} <= names
    return {key: buffer[key][:] for key in buffer.keys()}


def test_an_aloha_style_dataset_imports_with_the_aloha_mapping(tmp_path):
    source = _write_aloha_style(tmp_path / "aloha")
    out = tmp_path / "aloha_import.zarr"
    result = _run("diffpour.dataset.lerobot_import", str(tmp_path / "aloha"), f"out={out}",
                  "mapping=aloha", "map.observation.images.cam_low=camera_3")
    assert result.returncode == 0, result.stderr
    buffer = ReplayBuffer.open(out)
    assert buffer.keys() == ["action", "camera_0", "camera_1", "camera_2", "camera_3",
                             "joint_torque", "robot_state", "timestamp"]
    assert buffer.episode_lengths.tolist() == [14, 9]
    for key in ("robot_state", "joint_torque", "action"):
        np.testing.assert_array_equal(buffer[key][:], source[key])
    for camera, key in (("cam_high", "camera_0"), ("cam_left_wrist", "camera_1"),
                        ("cam_right_wrist", "camera_2"), ("cam_low", "camera_3")):
        assert _frame_error(buffer[key][:], source[camera]) < FRAME_ERROR
    # LeRobot's timestamp (float32, from each episode's start) as float64 seconds.
    assert buffer["timestamp"].dtype == np.float64
    np.testing.assert_array_equal(buffer["timestamp"][:14], np.arange(14) / 50)
    assert buffer.attrs["fps"] == 50
    assert "observation.images.cam_low" not in load_mapping("aloha")  # only with map.


def test_a_missing_mapped_key_stops_the_import_and_leaves_the_store_as_it_was(
        store, exported, tmp_path):
    out = tmp_path / "existing.zarr"
    shutil.copytree(store, out)
    before = _fingerprint(out)
    result = _run("diffpour.dataset.lerobot_import", str(exported), f"out={out}",
                  "mapping=aloha")  # names cam_high, which diffpour's export lacks
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "has no feature 'observation.images.cam_high', 'observation.images.cam_left_wrist'" \
        in lines[0]
    assert "observation.images.camera_0" in lines[0]  # what the dataset has
    assert _fingerprint(out) == before
    assert ReplayBuffer.open(out).n_episodes == 3
    # Into a new store: nothing is made.
    result = _run("diffpour.dataset.lerobot_import", str(exported), f"out={tmp_path / 'new'}",
                  "map.observation.effort_raw=joint_torque")
    assert result.returncode == 2
    assert "has no feature 'observation.effort_raw' (mapped to joint_torque)" in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing.zarr"]


def test_import_appends_and_a_failure_part_way_takes_its_episodes_out(store, exported,
                                                                         tmp_path):
    out = tmp_path / "two.zarr"
    import_lerobot(exported, out, progress=False)
    done = import_lerobot(exported, out, progress=False)
    assert done["appended"] and ReplayBuffer.open(out).n_episodes == 6
    assert [r["first_episode"] for r in ReplayBuffer.open(out).attrs["lerobot_import"]] == [0, 3]
    snapshot = tmp_path / "snapshot.zarr"
    shutil.copytree(out, snapshot)
    # A dataset whose last episode points past the end of its video: the first two are
    # appended, then the third fails.
    broken = tmp_path / "broken"
    shutil.copytree(exported, broken)
    path = broken / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    column = "videos/observation.images.camera_1/from_timestamp"
    shifted = table[column].to_numpy().copy()
    shifted[-1] += 100.0
    pq.write_table(table.set_column(table.column_names.index(column), column,
                                    pa.array(shifted)), path)
    with pytest.raises(LeRobotFormatError, match="no frame of observation.images.camera_1"):
        import_lerobot(broken, out, progress=False)
    after = ReplayBuffer.open(out)
    assert after.n_episodes == 6 and len(after.attrs["lerobot_import"]) == 2
    # The same files (no rows left past the end) and the same contents.
    assert _fingerprint(out).keys() == _fingerprint(snapshot).keys()
    assert (out / ".zattrs").read_text() == (snapshot / ".zattrs").read_text()
    _assert_same_store(out, snapshot, frame_error=0.0)


def test_bad_requests_are_refused_with_one_line(store, exported, tmp_path, capsys):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "file").write_text("x")
    cases = [
        (export_main, str(store), f"out={tmp_path / 'taken'}", "already exists"),
        (export_main, str(store), f"out={tmp_path / 'x'}", "fps=ten",
         "fps must be a whole number"),
        (export_main, str(store), f"out={tmp_path / 'x'}", "vcodec=vp9",
         "vcodec must be one of libsvtav1, h264"),
        (export_main, str(store), "episode=1", "unknown option 'episode'"),
        (import_main, str(store), f"out={tmp_path / 'x'}",
         "not a LeRobot dataset (no meta/info.json)"),
        (import_main, str(exported), f"out={tmp_path / 'taken'}", "already exists"),
        (import_main, str(exported), f"out={tmp_path / 'x'}", "mapping=koch",
         "mapping=koch: no such mapping; known: aloha"),
    ]
    for main, *args, message in cases:
        assert main(args) == 2, args
        stderr = capsys.readouterr().err
        assert message in stderr and len(stderr.strip().splitlines()) == 1, (args, stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]
    old = tmp_path / "v21"
    (old / "meta").mkdir(parents=True)
    (old / "meta/info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    with pytest.raises(LeRobotFormatError, match="codebase_version v2.1, this reads v3"):
        import_lerobot(old, tmp_path / "y")


# ------------------------------------------------------------------------- lerobot itself
LEROBOT_CHECK = textwrap.dedent('''
    """Run by lerobot's interpreter: load diffpour's export, then write an ALOHA-style
    dataset with lerobot for diffpour to import."""
    import json, sys
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    exported, frames_out, written = sys.argv[1:4]
    ds = LeRobotDataset("diffpour/export", root=exported)
    item = ds[7]
    np.save(frames_out, item["observation.images.camera_0"].numpy())
    result = {
        "num_frames": ds.num_frames, "num_episodes": ds.num_episodes, "fps": ds.fps,
        "features": {k: {"dtype": f["dtype"], "shape": list(f["shape"])}
                     for k, f in ds.features.items()},
        "video_keys": ds.meta.video_keys, "task": item["task"],
        "state": item["observation.state"].tolist(), "index": int(item["index"]),
        "lengths": [int(e["length"]) for e in ds.meta.episodes],
    }
    vector = {"dtype": "float32", "shape": (14,), "names": None}
    features = {"observation.state": vector, "observation.effort": vector, "action": vector,
                "observation.images.cam_high": {"dtype": "video", "shape": (32, 48, 3),
                                                "names": ["height", "width", "channels"]}}
    new = LeRobotDataset.create("test/aloha", fps=50, features=features, root=written,
                                robot_type="aloha", use_videos=True)
    rng = np.random.default_rng(0)
    arrays = {k: [] for k in features}
    for length in (12, 9):
        for i in range(length):
            frame = {k: rng.normal(size=14).astype(np.float32) for k in list(features)[:3]}
            image = np.full((32, 48, 3), 60, np.uint8)
            image[:, : 4 * i + 4] = 200  # a bar that grows a column block a step
            frame["observation.images.cam_high"] = image
            for k, v in frame.items():
                arrays[k].append(v)
            new.add_frame({**frame, "task": "transfer the cube"})
        new.save_episode()
    new.finalize()
    np.savez(written + ".npz", **{k: np.stack(v) for k, v in arrays.items()})
    print(json.dumps(result))
''')


def test_lerobot_loads_the_export_and_writes_what_diffpour_imports(store, exported, tmp_path):
    python = os.environ.get("DIFFPOUR_LEROBOT_PYTHON")
    if not python:
        pytest.skip("set DIFFPOUR_LEROBOT_PYTHON to a Python with lerobot installed (its "
                    "torch pins keep it out of this environment; see the README)")
    script = tmp_path / "check.py"
    script.write_text(LEROBOT_CHECK)
    written = tmp_path / "aloha_by_lerobot"
    env = {**os.environ, "HF_HOME": str(tmp_path / "hf"), "HF_HUB_OFFLINE": "1",
           "OMP_NUM_THREADS": "1"}
    result = subprocess.run([python, str(script), str(exported), str(tmp_path / "frame.npy"),
                             str(written)], capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    loaded = json.loads(result.stdout.strip().splitlines()[-1])
    buffer = ReplayBuffer.open(store)
    assert (loaded["num_frames"], loaded["num_episodes"], loaded["fps"]) == (
        buffer.n_steps, 3, 10)
    assert loaded["lengths"] == buffer.episode_lengths.tolist()
    assert loaded["video_keys"] == [f"observation.images.{c}" for c in CAMERAS]
    info = read_info(exported)
    assert loaded["features"] == {k: {"dtype": f["dtype"], "shape": f["shape"]}
                                  for k, f in info["features"].items()}
    assert loaded["task"] == "pour the rice" and loaded["index"] == 7
    np.testing.assert_allclose(loaded["state"], buffer["robot_state"][7], rtol=1e-6)
    frame = np.load(tmp_path / "frame.npy")  # (3, H, W) float in [0, 1]
    assert frame.shape == (3, 48, 64)
    assert _frame_error(frame.transpose(1, 2, 0) * 255, buffer["camera_0"][7]) < FRAME_ERROR

    out = tmp_path / "from_lerobot.zarr"
    only_top = {"observation.images.cam_left_wrist": "", "observation.images.cam_right_wrist": ""}
    import_lerobot(written, out, load_mapping("aloha"), only_top, progress=False)
    source = np.load(str(written) + ".npz")
    imported = ReplayBuffer.open(out)
    assert imported.episode_lengths.tolist() == [12, 9]
    for feature, key in (("observation.state", "robot_state"), ("action", "action"),
                         ("observation.effort", "joint_torque")):
        np.testing.assert_array_equal(imported[key][:], source[feature])
    frames = imported["camera_0"][:]
    assert _frame_error(frames, source["observation.images.cam_high"]) < FRAME_ERROR
    np.testing.assert_array_equal(imported["timestamp"][:12], np.arange(12) / 50)
