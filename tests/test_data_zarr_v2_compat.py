"""A zarr-format-2 store laid out like diffusion_policy's real-robot datasets opens as is."""

import json

import imagecodecs.numcodecs as icn
import numcodecs
import numpy as np
import zarr
from zarr.storage import LocalStore

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.pouring_image_dataset import PouringImageDataset

H, W = 48, 64


def _write_diffusion_policy_store(path, lengths, seed=0):
    """data/<key> + meta/episode_ends, Blosc low-dim, imagecodecs Jpeg2k frames."""
    rng = np.random.default_rng(seed)
    total = int(sum(lengths))
    yy, xx = np.mgrid[0:H, 0:W]
    frames = np.stack(
        [
            np.stack([(xx * 4 + t) % 256, (yy * 5 + 2 * t) % 256, (xx + yy + t) % 256], -1)
            for t in range(total)
        ]
    ).astype(np.uint8)
    low_dim = {
        "robot_eef_pose": rng.normal(size=(total, 6)).astype(np.float32),
        "action": rng.normal(size=(total, 6)).astype(np.float32),
        "timestamp": np.arange(total, dtype=np.float64) / 10.0,
    }
    root = zarr.open_group(LocalStore(str(path)), mode="w", zarr_format=2)
    data = root.create_group("data")
    meta = root.create_group("meta")
    blosc = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    for key, value in low_dim.items():
        arr = data.create_array(
            key, shape=value.shape, dtype=value.dtype, chunks=value.shape, compressors=[blosc]
        )
        arr[:] = value
    cam = data.create_array(
        "camera_0",
        shape=frames.shape,
        dtype="uint8",
        chunks=(1, H, W, 3),
        compressors=[icn.Jpeg2k(level=50)],
    )
    cam[:] = frames
    ends = np.cumsum(lengths).astype(np.int64)
    meta.create_array(
        "episode_ends", shape=ends.shape, dtype="int64", chunks=ends.shape, compressors=[blosc]
    )[:] = ends
    return frames, low_dim, ends


def test_open_diffusion_policy_store_unchanged(tmp_path):
    path = tmp_path / "dp_real.zarr"
    frames, low_dim, ends = _write_diffusion_policy_store(path, [9, 12, 7])
    meta = json.loads((path / "data" / "camera_0" / ".zarray").read_text())
    assert meta["compressor"]["id"] == "imagecodecs_jpeg2k"
    before = sorted(p.relative_to(path).as_posix() for p in path.rglob("*"))

    rb = ReplayBuffer.open(path, mode="r")
    np.testing.assert_array_equal(rb.episode_ends, ends)
    assert rb.keys() == ["action", "camera_0", "robot_eef_pose", "timestamp"]
    ep = rb.get_episode(1)
    np.testing.assert_array_equal(ep["robot_eef_pose"], low_dim["robot_eef_pose"][9:21])
    decoded = ep["camera_0"].astype(int)
    assert decoded.shape == (12, H, W, 3)
    assert np.abs(decoded - frames[9:21]).mean() < 6  # Jpeg2k level 50 is near-lossless

    mem = ReplayBuffer.copy_from_path(path, keys=["camera_0", "action"], progress=False)
    np.testing.assert_array_equal(mem["camera_0"][:], rb["camera_0"][:])

    shape_meta = {
        "obs": {
            "camera_0": {"shape": [3, 24, 32], "type": "rgb"},
            "robot_eef_pose": {"shape": [6], "type": "low_dim"},
        },
        "action": {"shape": [6]},
    }
    ds = PouringImageDataset(path, shape_meta, horizon=4, n_obs_steps=2, n_action_steps=2)
    sample = ds[0]
    assert sample["obs"]["camera_0"].shape == (2, 3, 24, 32)
    assert sample["action"].shape == (4, 6)
    after = sorted(p.relative_to(path).as_posix() for p in path.rglob("*"))
    assert after == before  # reading never touched the store


def test_open_and_copy_zipped_store(tmp_path):
    """diffusion_policy caches image datasets as <hash>.zarr.zip (entries = store keys)."""
    import zipfile

    folder = tmp_path / "dp_real.zarr"
    frames, low_dim, ends = _write_diffusion_policy_store(folder, [5, 6])
    zipped = tmp_path / "cache.zarr.zip"
    with zipfile.ZipFile(zipped, "w", compression=zipfile.ZIP_STORED) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(folder).as_posix())

    rb = ReplayBuffer.open(zipped)
    np.testing.assert_array_equal(rb.episode_ends, ends)
    np.testing.assert_array_equal(rb["action"][:], low_dim["action"])
    mem = ReplayBuffer.copy_from_path(zipped, keys=["camera_0"], progress=False)
    assert mem.keys() == ["camera_0"]
    np.testing.assert_array_equal(mem["camera_0"][:], ReplayBuffer.open(folder)["camera_0"][:])
    assert np.abs(mem["camera_0"][3].astype(int) - frames[3]).mean() < 6
