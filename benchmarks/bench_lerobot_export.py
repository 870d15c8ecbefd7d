"""Speed of replay buffer -> LeRobot v3 export (and back), in steps per second.

Writes a kuka_pouring store with three 240x320 cameras into a temporary folder, its frames
either the synthetic dataset's coloured blobs (easy for a video codec) or drifting crops of a
photograph (closer to camera footage), exports it with each video codec and imports the
result again. A step is one row: three camera frames plus the low-dimensional keys.

    .venv/bin/python benchmarks/bench_lerobot_export.py                 # 3 x 100 steps
    .venv/bin/python benchmarks/bench_lerobot_export.py --episodes 1 --steps 40 --frames blobs
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.lerobot_export import VCODECS, export_lerobot
from diffpour.dataset.lerobot_import import import_lerobot
from diffpour.dataset.synthetic import make_synthetic_episode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_convert_bags import DriftingPhoto  # noqa: E402  (the bag benchmark's footage)

CAMERAS = ("camera_0", "camera_1", "camera_2")
SIZE = (240, 320)


def write_store(path: Path, episodes: int, steps: int, frames: str) -> None:
    rng = np.random.default_rng(0)
    photo = DriftingPhoto(*SIZE) if frames == "photo" else None
    buffer = ReplayBuffer.create(path)
    for e in range(episodes):
        episode = make_synthetic_episode(rng, steps, SIZE, CAMERAS, start_time=100.0 * e)
        if photo is not None:
            for c, key in enumerate(CAMERAS):
                episode[key] = np.stack([photo(c, e * steps + i) for i in range(steps)])
        buffer.add_episode(episode)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--frames", choices=("blobs", "photo", "both"), default="both")
    parser.add_argument("--vcodecs", nargs="+", default=list(VCODECS), choices=VCODECS)
    args = parser.parse_args()
    kinds = ("blobs", "photo") if args.frames == "both" else (args.frames,)
    total = args.episodes * args.steps
    print(f"{args.episodes} episodes x {args.steps} steps, 3 cameras at {SIZE[0]}x{SIZE[1]}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for kind in kinds:
            store = tmp / f"{kind}.zarr"
            write_store(store, args.episodes, args.steps, kind)
            for vcodec in args.vcodecs:
                out = tmp / f"{kind}_{vcodec}"
                written = export_lerobot(store, out, vcodec=vcodec, progress=False)
                size = sum(p.stat().st_size for p in (out / "videos").rglob("*.mp4"))
                started = time.perf_counter()
                import_lerobot(out, tmp / f"{kind}_{vcodec}.zarr", progress=False)
                back = time.perf_counter() - started
                print(f"{kind:5s} {vcodec:9s}  export {total / written['seconds']:6.1f} steps/s "
                      f"({written['seconds']:.1f} s, videos {size / total / 3 / 1000:.1f} kB a "
                      f"frame)   import {total / back:6.1f} steps/s ({back:.1f} s)")


if __name__ == "__main__":
    main()
