"""Data-loading throughput of PouringImageDataset, and what camera frames cost.

Writes a temporary kuka_pouring store whose frames are natural-image crops (so JPEG sizes
and decode times are those of camera footage, not of flat synthetic blobs), then measures:

- bytes per camera frame on disk and in the in-memory copy, JPEG decode time per frame,
  and the projected in-memory size of 150 demos x 300 steps x 3 cameras;
- samples/s of a torch DataLoader (batch 64) with 0 and 2 workers, disk vs memory, and
  with frames returned as uint8 instead of float32 (in-memory);
- peak RSS of the main process and of the workers;
- for a dataset without cameras (joint state and torque), ms per batch of 128 gathered in
  one index per key (``__getitems__``, what the DataLoader calls) against one window at a
  time, in the same run.

    .venv/bin/python benchmarks/bench_dataloader.py            # the issue's setting
    .venv/bin/python benchmarks/bench_dataloader.py --quick    # a short smoke run
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from matplotlib import cbook

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.pouring_image_dataset import PouringImageDataset
from diffpour.dataset.synthetic import make_synthetic_episode

CAMERAS = ("camera_0", "camera_1", "camera_2")


def natural_frames(n: int, h: int, w: int, seed: int) -> np.ndarray:
    """(n, h, w, 3) uint8 crops of a photograph, drifting over time like a moving camera."""
    with cbook.get_sample_data("grace_hopper.jpg") as f:
        photo = cv2.imdecode(np.frombuffer(f.read(), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    photo = cv2.resize(photo, (int(w * 1.3), int(h * 1.3)), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(seed)
    dy, dx = photo.shape[0] - h, photo.shape[1] - w
    path = np.cumsum(rng.normal(0, 1.5, size=(n, 2)), axis=0)
    ys = (np.abs(path[:, 0]) % dy).astype(int)
    xs = (np.abs(path[:, 1]) % dx).astype(int)
    return np.stack([photo[y : y + h, x : x + w] for y, x in zip(ys, xs, strict=True)])


def write_store(path: Path, n_episodes: int, length: int, h: int, w: int) -> None:
    rb = ReplayBuffer.create(path)
    rng = np.random.default_rng(0)
    for e in range(n_episodes):
        episode = make_synthetic_episode(rng, length, image_shape=(h, w), cameras=())
        for c, name in enumerate(CAMERAS):
            episode[name] = natural_frames(length, h, w, seed=100 * e + c)
        rb.add_episode(episode)


def frame_costs(path: Path, n_decode: int) -> dict[str, float]:
    disk = ReplayBuffer.open(path)
    mem = ReplayBuffer.copy_from_path(path, progress=False)
    n_frames = disk.n_steps * len(CAMERAS)
    disk_bytes = sum(disk.chunk_info()[c]["nbytes_stored"] for c in CAMERAS)
    mem_bytes = sum(mem.chunk_info()[c]["nbytes_stored"] for c in CAMERAS)
    cam = mem["camera_0"]
    idx = np.random.default_rng(0).integers(0, disk.n_steps, size=n_decode)
    t0 = time.perf_counter()
    for i in idx:
        cam[int(i)]
    decode_ms = (time.perf_counter() - t0) / n_decode * 1e3
    raw = disk["camera_0"].shape[1:]
    per_frame_mem = mem_bytes / n_frames
    return {
        "frame_shape": raw,
        "raw_bytes_per_frame": float(np.prod(raw)),
        "disk_bytes_per_frame": disk_bytes / n_frames,
        "memory_bytes_per_frame": per_frame_mem,
        "decode_ms_per_frame": decode_ms,
        "projected_memory_gb_150x300x3": per_frame_mem * 150 * 300 * 3 / 1e9,
        "projected_raw_gb_150x300x3": float(np.prod(raw)) * 150 * 300 * 3 / 1e9,
    }


def _cpu_seconds() -> float:
    """User + system CPU time of this process and of its finished children (workers)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def loader_rate(
    ds: PouringImageDataset, workers: int, batch: int, n_batches: int
) -> tuple[float, float]:
    """(wall-clock samples/s, CPU ms per sample). The CPU cost includes the workers (they
    are joined before it is read) and the untimed first batch; on a shared machine it is
    the figure that does not depend on what else runs."""
    cpu0 = _cpu_seconds()
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=batch,
        shuffle=True,
        num_workers=workers,
        persistent_workers=False,
        generator=torch.Generator().manual_seed(0),
    )
    it = iter(loader)
    n_total = next(it)["action"].shape[0]  # worker start-up and first fetch: not timed
    t0 = time.perf_counter()
    n = 0
    for _ in range(n_batches):
        try:
            b = next(it)
        except StopIteration:
            break
        n += b["action"].shape[0]
    rate = n / (time.perf_counter() - t0)
    del it, loader  # joins the workers, so their CPU time is counted
    cpu_ms = (_cpu_seconds() - cpu0) / (n_total + n) * 1e3
    return rate, cpu_ms


def low_dim_batch_ms(path: Path, shape_meta: dict, horizon: int, n_obs_steps: int,
                     batch: int, n_batches: int) -> tuple[float, float]:
    """(ms per batch gathered at once, ms per batch read one window at a time), both
    collated as the DataLoader does, for ``shape_meta`` without its cameras."""
    obs = {key: spec for key, spec in shape_meta["obs"].items() if spec["type"] != "rgb"}
    meta = {**shape_meta, "obs": obs}
    ds = PouringImageDataset(path, meta, horizon=horizon, n_obs_steps=n_obs_steps,
                             n_action_steps=6)
    rng = np.random.default_rng(0)
    batches = [rng.integers(0, len(ds), batch).tolist() for _ in range(n_batches)]
    collate = torch.utils.data.default_collate
    timings = []
    for fetch in (ds.__getitems__, lambda idx: [ds[i] for i in idx]):
        t0 = time.perf_counter()
        for idx in batches:
            collate(fetch(idx))
        timings.append((time.perf_counter() - t0) / n_batches * 1e3)
    return timings[0], timings[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--episode-length", type=int, default=100)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--batches", type=int, default=10, help="timed batches per setting")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--n-obs-steps", type=int, default=3)
    parser.add_argument("--dir", type=str, default=None, help="where to write the store")
    parser.add_argument("--quick", action="store_true", help="small store, few batches")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.episode_length, args.batches = 3, 40, 3

    torch.set_num_threads(1)
    shape_meta = {
        "obs": {
            **{c: {"shape": [3, args.height, args.width], "type": "rgb"} for c in CAMERAS},
            "robot_state": {"shape": [16], "type": "low_dim"},
            "joint_torque": {"shape": [14], "type": "low_dim"},
        },
        "action": {"shape": [16]},
    }
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        path = Path(tmp) / "bench.zarr"
        t0 = time.perf_counter()
        write_store(path, args.episodes, args.episode_length, args.height, args.width)
        print(
            f"store: {args.episodes} episodes x {args.episode_length} steps x "
            f"{len(CAMERAS)} cameras {args.height}x{args.width}, written in "
            f"{time.perf_counter() - t0:.1f} s"
        )
        for key, value in frame_costs(path, n_decode=200).items():
            print(f"  {key}: {value:.3f}" if isinstance(value, float) else f"  {key}: {value}")

        print(
            f"DataLoader: batch {args.batch_size}, horizon {args.horizon}, "
            f"n_obs_steps {args.n_obs_steps}, {args.batches} timed batches"
        )
        settings = [(False, "float32"), (True, "float32"), (True, "uint8")]
        for in_memory, rgb_dtype in settings:
            ds = PouringImageDataset(
                path,
                shape_meta,
                horizon=args.horizon,
                n_obs_steps=args.n_obs_steps,
                n_action_steps=6,
                in_memory=in_memory,
                rgb_dtype=rgb_dtype,
            )
            probe = range(0, len(ds), max(1, len(ds) // 100))
            t0 = time.perf_counter()
            for i in probe:
                ds[i]
            getitem_ms = (time.perf_counter() - t0) / len(probe)
            where = "memory" if in_memory else "disk"
            print(f"  {where:6s} rgb {rgb_dtype:7s} __getitem__: {getitem_ms * 1e3:6.2f} ms")
            for workers in args.workers:
                rate, cpu_ms = loader_rate(ds, workers, args.batch_size, args.batches)
                # What an otherwise idle machine would give: CPU cost spread over the cores.
                cores = min(max(workers, 1), os.cpu_count() or 1)
                print(
                    f"  {where:6s} rgb {rgb_dtype:7s} workers={workers}: {rate:7.1f} samples/s, "
                    f"{cpu_ms:5.1f} CPU ms/sample -> {cores * 1e3 / cpu_ms:6.1f} samples/s "
                    f"on {cores} idle core(s)"
                )
            del ds

        at_once, one_by_one = low_dim_batch_ms(
            path, shape_meta, args.horizon, args.n_obs_steps, batch=128,
            n_batches=max(args.batches, 20),
        )
        print(
            f"  without cameras, batch 128: {at_once:.2f} ms gathered at once, "
            f"{one_by_one:.2f} ms one window at a time ({one_by_one / at_once:.1f}x)"
        )

    self_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"peak RSS: main {self_mb:.0f} MB, largest worker {child_mb:.0f} MB")
    print(f"load average while measuring: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
