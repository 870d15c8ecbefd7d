"""ReplayBuffer on real zarr stores: round trips, refusals, attrs, copies, chunking."""

import json

import numpy as np
import pytest
import zarr

from diffpour.common.codecs import blosc_codec
from diffpour.common.replay_buffer import ReplayBuffer


def _frames(rng, length, h, w):
    """Smooth gradients with a random shift per frame (what a camera sees, not noise)."""
    yy, xx = np.mgrid[0:h, 0:w]
    shift = rng.uniform(0, 2 * np.pi, size=(length, 1, 1, 1))
    chan = np.array([1.0, 2.0, 3.0])
    img = 127 + 100 * np.sin(xx[None, ..., None] / w * chan * 3 + yy[None, ..., None] / h + shift)
    return img.astype(np.uint8)


def _episode(rng, length, h=24, w=32):
    return {
        "camera_0": _frames(rng, length, h, w),
        "robot_state": rng.normal(size=(length, 16)).astype(np.float32),
        "timestamp": np.arange(length, dtype=np.float64) / 10.0,
    }


def test_disk_round_trip_and_reopen(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "demo.zarr"
    rb = ReplayBuffer.create(path)
    episodes = [_episode(rng, n) for n in (5, 7, 3)]
    for ep in episodes:
        rb.add_episode(ep)
    assert rb.n_episodes == 3 and rb.n_steps == 15
    np.testing.assert_array_equal(rb.episode_ends, [5, 12, 15])
    np.testing.assert_array_equal(rb.episode_lengths, [5, 7, 3])

    ro = ReplayBuffer.open(path, mode="r")
    assert ro.keys() == ["camera_0", "robot_state", "timestamp"]
    assert "robot_state" in ro and "action" not in ro
    got = ro.get_episode(1)
    np.testing.assert_array_equal(got["robot_state"], episodes[1]["robot_state"])
    np.testing.assert_array_equal(got["timestamp"], episodes[1]["timestamp"])
    # JPEG is lossy: frames come back close, not equal.
    err = np.abs(got["camera_0"].astype(int) - episodes[1]["camera_0"]).mean()
    assert got["camera_0"].shape == (7, 24, 32, 3) and 0 < err < 4
    sl = ro.get_steps_slice(4, 6, keys=["robot_state"])
    np.testing.assert_array_equal(sl["robot_state"][0], episodes[0]["robot_state"][4])
    np.testing.assert_array_equal(sl["robot_state"][1], episodes[1]["robot_state"][0])
    assert ro["robot_state"][-1].shape == (16,) and ro["camera_0"][:, 0, 0].shape == (15, 3)
    with pytest.raises(PermissionError):
        ro.add_episode(_episode(rng, 2))

    rw = ReplayBuffer.open(path, mode="a")
    rw.add_episode(_episode(rng, 4))
    assert ReplayBuffer.open(path).n_episodes == 4


def test_default_chunks_and_codecs(tmp_path):
    rb = ReplayBuffer.create(tmp_path / "c.zarr")
    rb.add_episode(_episode(np.random.default_rng(1), 6))
    info = rb.chunk_info()
    assert info["camera_0"]["chunks"] == (1, 24, 32, 3)
    assert "Jpeg" in info["camera_0"]["compressors"][0]
    assert info["robot_state"]["chunks"][0] > 1000  # chunked along time
    assert "zstd" in info["robot_state"]["compressors"][0]
    meta = json.loads((tmp_path / "c.zarr" / "data" / "camera_0" / ".zarray").read_text())
    assert meta["zarr_format"] == 2 and meta["compressor"]["id"] == "imagecodecs_jpeg"


def test_overrides_per_key(tmp_path):
    rb = ReplayBuffer.create(tmp_path / "o.zarr")
    ep = _episode(np.random.default_rng(2), 6)
    rb.add_episode(ep, chunks={"robot_state": (2, 16)}, compressors={"camera_0": None})
    assert rb["robot_state"].chunks == (2, 16)
    assert rb["camera_0"].compressors == ()
    np.testing.assert_array_equal(rb["camera_0"][:], ep["camera_0"])  # lossless now


def test_add_episode_refusals_write_nothing(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "r.zarr"
    rb = ReplayBuffer.create(path)
    rb.add_episode(_episode(rng, 4))
    before = {k: rb[k][:] for k in rb.keys()}

    bad_len = _episode(rng, 4)
    bad_len["timestamp"] = bad_len["timestamp"][:3]
    with pytest.raises(ValueError, match=r"differ in length.*'timestamp': 3"):
        rb.add_episode(bad_len)
    bad_keys = _episode(rng, 4)
    bad_keys["action"] = bad_keys.pop("robot_state")
    with pytest.raises(ValueError, match=r"missing \['robot_state'\], unexpected \['action'\]"):
        rb.add_episode(bad_keys)
    bad_dtype = _episode(rng, 4)
    bad_dtype["robot_state"] = bad_dtype["robot_state"].astype(np.float64)
    with pytest.raises(ValueError, match="'robot_state': dtype expected float32, found float64"):
        rb.add_episode(bad_dtype)
    bad_shape = _episode(rng, 4, h=12)
    with pytest.raises(ValueError, match=r"'camera_0': trailing shape expected \(24, 32, 3\)"):
        rb.add_episode(bad_shape)

    again = ReplayBuffer.open(path)
    assert again.n_episodes == 1
    for key, value in before.items():
        assert again[key].array.shape[0] == 4  # no array grew
        np.testing.assert_array_equal(again[key][:], value)


def test_create_refuses_existing_store_and_attrs_persist(tmp_path):
    path = tmp_path / "a.zarr"
    rb = ReplayBuffer.create(path)
    rb.attrs["converted_bags"] = ["bag_0", "bag_1"]
    with pytest.raises(FileExistsError, match="a.zarr"):
        ReplayBuffer.create(path)
    assert ReplayBuffer.open(path).attrs["converted_bags"] == ["bag_0", "bag_1"]
    with pytest.raises(ValueError, match="not a replay buffer"):
        ReplayBuffer.open(tmp_path / "a.zarr" / "data")


def _store_of(path, rng, lengths) -> ReplayBuffer:
    rb = ReplayBuffer.create(path)
    for n in lengths:
        rb.add_episode(_episode(rng, n))
    return rb


def test_copy_from_path_selected_keys_and_memory_buffer(tmp_path):
    rng = np.random.default_rng(4)
    path = tmp_path / "m.zarr"
    rb = _store_of(path, rng, (3, 5))
    mem = ReplayBuffer.copy_from_path(path, keys=["camera_0", "robot_state"], progress=False)
    assert mem.backend == "memory" and mem.keys() == ["camera_0", "robot_state"]
    np.testing.assert_array_equal(mem.episode_ends, [3, 8])
    np.testing.assert_array_equal(mem["camera_0"][:], rb["camera_0"][:])  # same JPEG bytes
    # Frames stay compressed in memory: stored bytes well below raw bytes.
    info = mem.chunk_info()["camera_0"]
    assert info["nbytes_stored"] < info["nbytes"]
    with pytest.raises(KeyError, match="action"):
        ReplayBuffer.copy_from_path(path, keys=["action"])

    scratch = ReplayBuffer.create()  # in-memory, writable
    scratch.add_episode(_episode(rng, 2))
    scratch.drop_episode()
    scratch.add_episode(_episode(rng, 3))
    assert scratch.n_episodes == 1 and scratch.n_steps == 3


def test_zarr_format_3_store_opens_appends_and_copies(tmp_path):
    import zarr

    path = tmp_path / "v3.zarr"
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    state = np.arange(12, dtype=np.float32).reshape(6, 2)
    root.create_array("data/robot_state", shape=state.shape, dtype="float32", chunks=(4, 2))[:] = (
        state
    )
    root.create_array("meta/episode_ends", shape=(2,), dtype="int64")[:] = [2, 6]
    rb = ReplayBuffer.open(path, mode="a")
    np.testing.assert_array_equal(rb.get_episode(1)["robot_state"], state[2:])
    rb.add_episode({"robot_state": np.ones((3, 2), np.float32)})
    mem = ReplayBuffer.copy_from_path(path, progress=False)
    np.testing.assert_array_equal(mem.episode_ends, [2, 6, 9])
    np.testing.assert_array_equal(mem["robot_state"][6:], np.ones((3, 2)))


@pytest.mark.parametrize("codec", ["default", None, "blosc"])
def test_one_step_chunks_hold_the_bytes_zarr_writes(tmp_path, codec):
    # add_episode stores one-step chunks itself (zarr's per-chunk write is slow): each
    # chunk must hold what zarr's own write of the same array stores.
    rng = np.random.default_rng(5)
    episodes = [_episode(rng, n) for n in (4, 3)]
    compressors = {} if codec == "default" else {"camera_0": codec and blosc_codec()}
    compressors["robot_state"] = blosc_codec()
    rb = ReplayBuffer.create(tmp_path / "ours.zarr")
    for ep in episodes:
        # robot_state chunked one step per chunk too: a float array takes the same path
        rb.add_episode(ep, chunks={"robot_state": (1, 16)}, compressors=compressors)
    for name in ("camera_0", "robot_state"):
        ours = zarr.open_array(tmp_path / "ours.zarr" / "data" / name, mode="r")
        values = np.concatenate([ep[name] for ep in episodes])
        reference = zarr.create_array(
            tmp_path / "zarr_itself.zarr" / name,
            shape=values.shape,
            dtype=values.dtype,
            chunks=ours.chunks,
            compressors=ours.compressors or None,
            zarr_format=2,
        )
        reference[:] = values
        folder = tmp_path / "ours.zarr" / "data" / name
        chunk_files = sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))
        assert len(chunk_files) == len(values)
        for file in chunk_files:
            expected = (tmp_path / "zarr_itself.zarr" / name / file).read_bytes()
            assert (folder / file).read_bytes() == expected, file
    reopened = ReplayBuffer.open(tmp_path / "ours.zarr")
    np.testing.assert_array_equal(
        reopened["robot_state"][:], np.concatenate([ep["robot_state"] for ep in episodes])
    )
    if codec is None:  # stored raw: the frames come back exactly
        np.testing.assert_array_equal(
            reopened["camera_0"][:], np.concatenate([ep["camera_0"] for ep in episodes])
        )


def test_add_key_fills_every_committed_step_and_refuses_what_it_would_overwrite(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "demo.zarr"
    rb = _store_of(path, rng, (4, 6))
    rb.add_key("offset", np.zeros(16, dtype=np.float32))
    reopened = ReplayBuffer.open(path, mode="a")
    assert reopened["offset"].shape == (10, 16) and reopened["offset"].dtype == np.float32
    assert np.all(reopened["offset"][:] == 0.0)
    with pytest.raises(ValueError, match="'offset' is already in the store"):
        reopened.add_key("offset", np.ones(16, dtype=np.float32))
    # Later episodes carry the new key like the others.
    reopened.add_episode({**_episode(rng, 3), "offset": np.ones((3, 16), dtype=np.float32)})
    np.testing.assert_array_equal(ReplayBuffer.open(path)["offset"][:, 0], [0] * 10 + [1] * 3)
    with pytest.raises(PermissionError):
        ReplayBuffer.open(path).add_key("other", np.zeros(2))
