"""`python -m diffpour.dataset.info` on real stores (diffpour's and diffusion_policy's), a store
read with plain zarr outside diffpour, and the error for a codec this environment lacks."""

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from test_data_zarr_v2_compat import _write_diffusion_policy_store

from diffpour.common.codecs import MissingCodecError
from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.info import dataset_info, format_info, main
from diffpour.dataset.synthetic import write_synthetic_pouring_dataset

REPO = Path(__file__).resolve().parents[1]
COLLECTION = {  # attributes as the simulator's collection records them
    "sim_collection": {
        "tried": list(range(1000, 1012)),
        "episode_seeds": [1000, 1001, 1003],
        "failures": {"1002": "spillage"},
        "episode_fill": [{"mass": 0.2, "grains": 80}] * 3,
        "sim_version": 2,
    },
    "phase_names": ["RIGHT_REACH", "RIGHT_GRASP", "RIGHT_LIFT", "LEFT_REACH", "LEFT_GRASP",
                    "POUR", "WAIT", "DONE"],
}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("info") / "pour.zarr"
    write_synthetic_pouring_dataset(path, n_episodes=3, episode_length=24, length_jitter=4,
                                    image_shape=(24, 32), seed=2)
    buffer = ReplayBuffer.open(path, mode="a")
    for key, value in COLLECTION.items():
        buffer.attrs[key] = value
    return path


def test_summary_of_a_diffpour_store(store):
    info = dataset_info(store, frames=5)
    buffer = ReplayBuffer.open(store)
    assert info["episodes"] == 3 and info["steps"] == buffer.n_steps
    assert info["episode_lengths"] == [int(n) for n in buffer.episode_lengths]
    assert info["zarr_format"] == 2
    assert info["size_on_disk"] == sum(p.stat().st_size for p in store.rglob("*") if p.is_file())
    assert info["rate"]["hz"] == pytest.approx(10.0)  # synthetic episodes run at 10 Hz
    assert info["rate"]["source"] == "median step of data/timestamp"
    assert sorted(info["keys"]) == buffer.keys()
    for key in buffer.keys():
        item, values = info["keys"][key], buffer[key][:]
        assert item["dtype"] == str(values.dtype) and item["shape"] == list(values.shape)
        if key.startswith("camera_"):
            assert item["codecs"] == ["imagecodecs_jpeg"] and item["range_over"] == "5 frames"
            assert item["chunks"] == [1, 24, 32, 3]
            assert item["stored_bytes"] < item["raw_bytes"] / 2
        else:
            assert item["codecs"] == ["blosc"] and item["range_over"] == "all steps"
            assert item["range"] == pytest.approx([values.min(), values.max()])
        assert item["stored_bytes"] > 0 and item["non_finite"] == 0
    collection = info["attributes"]["sim_collection"]
    assert collection["tried"] == {"list_of": 12, "first": [1000, 1001, 1002]}
    assert collection["failures"] == {"1002": "spillage"}
    assert collection["episode_fill"] == {"list_of": 3}
    assert info["attributes"]["phase_names"]["list_of"] == 8
    assert info["attributes"]["fps"] == 10.0

    text = format_info(info)
    assert f"episodes: 3 ({buffer.n_steps} steps)" in text
    assert "rate: 10 Hz (median step of data/timestamp)" in text
    row = next(line for line in text.splitlines() if line.startswith("robot_state "))
    assert "float32" in row and f"({buffer.n_steps}, 16)" in row and "blosc" in row
    assert "    tried: list of 12 (1000, 1001, 1002, ...)" in text
    assert '    failures:\n      1002: "spillage"' in text


def test_command_line_text_and_json(store, capsys):
    assert main([str(store), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(json.dumps(dataset_info(store)))
    result = subprocess.run([sys.executable, "-m", "diffpour.dataset.info", str(store)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"{store}: zarr format 2, ")
    assert "camera_2" in result.stdout and "imagecodecs_jpeg" in result.stdout


@pytest.mark.parametrize("zipped", [False, True], ids=["directory", "zip"])
def test_summary_of_a_diffusion_policy_store(tmp_path, zipped):
    path = tmp_path / "dp_real.zarr"
    frames, low_dim, ends = _write_diffusion_policy_store(path, [9, 12, 7])
    if zipped:
        path = Path(shutil.make_archive(str(tmp_path / "cache.zarr"), "zip", root_dir=path))
    info = dataset_info(path)
    assert info["episode_lengths"] == [9, 12, 7] and info["steps"] == 28
    assert info["keys"]["camera_0"]["codecs"] == ["imagecodecs_jpeg2k"]
    assert info["keys"]["robot_eef_pose"]["range"] == pytest.approx(
        [low_dim["robot_eef_pose"].min(), low_dim["robot_eef_pose"].max()])
    assert info["rate"]["hz"] == pytest.approx(10.0)
    assert info["attributes"] == {}
    assert info["size_on_disk"] == (path.stat().st_size if zipped else sum(
        p.stat().st_size for p in path.rglob("*") if p.is_file()))


def test_plain_zarr_reads_a_store_after_registering_imagecodecs(store):
    """What the README says to do outside diffpour, in an interpreter that never imports it."""
    script = textwrap.dedent(f"""
        import sys, zarr
        root = zarr.open_group({str(store)!r}, mode="r")
        try:
            root["data/camera_0"][:1]
        except Exception as err:
            print("before:", type(err).__name__, err)
        from imagecodecs.numcodecs import register_codecs
        register_codecs()
        ends = root["meta/episode_ends"][:]
        frames = root["data/camera_0"][: int(ends[0])]
        print("after:", frames.shape, int(frames.astype("int64").sum()))
        print("diffpour imported:", any(m.startswith("diffpour") for m in sys.modules))
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    buffer = ReplayBuffer.open(store)
    first = buffer.get_episode(0)["camera_0"]
    lines = result.stdout.splitlines()
    assert lines[0].startswith("before: UnknownCodecError") and "imagecodecs_jpeg" in lines[0]
    assert lines[1] == f"after: {first.shape} {int(first.astype(np.int64).sum())}"
    assert lines[2] == "diffpour imported: False"


def test_a_missing_codec_is_named_with_the_fix(store, tmp_path, capsys):
    broken = tmp_path / "broken.zarr"
    shutil.copytree(store, broken)
    meta_path = broken / "data" / "camera_1" / ".zarray"
    meta = json.loads(meta_path.read_text())
    meta["compressor"]["id"] = "imagecodecs_jpegzz"  # a codec no imagecodecs provides
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(MissingCodecError) as error:
        ReplayBuffer.open(broken)
    message = str(error.value)
    assert f"{broken}: data/camera_1 is compressed with the codec 'imagecodecs_jpegzz'" in message
    assert "imagecodecs.numcodecs.register_codecs()" in message
    assert main([str(broken)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("info: error: ") and "'imagecodecs_jpegzz'" in err
    assert len(err.splitlines()) == 1
    assert main([str(tmp_path / "nothing.zarr")]) == 2
    assert "no zarr store there" in capsys.readouterr().err
