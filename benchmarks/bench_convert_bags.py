"""Speed of ROS 2 bag → zarr conversion, in recorded seconds per wall-clock second.

Writes a recording like the lab's into a temporary folder (three 640x480 cameras at 30 FPS,
joint states of both arms at 200 Hz, gripper commands, wrenches, commanded joint positions)
with natural-image frames, so codec costs are those of camera footage, then converts it with
the shipped config (10 Hz, 240x320) and reports the conversion speed, split into reading the
bag (read + align + decode + resize) and writing the dataset (JPEG-compressed frames).

    .venv/bin/python benchmarks/bench_convert_bags.py                 # 20 s, raw and jpeg
    .venv/bin/python benchmarks/bench_convert_bags.py --quick         # 5 s smoke run
    .venv/bin/python benchmarks/bench_convert_bags.py --formats jpeg --storage mcap
"""

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from matplotlib import cbook
from omegaconf import OmegaConf

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.real_world.bags.conversion_spec import ConversionSpec
from diffpour.real_world.bags.convert import convert_bags
from diffpour.real_world.bags.episode import read_episode
from diffpour.real_world.bags.synthetic import write_synthetic_bag

CONFIG = Path(__file__).resolve().parents[1] / "conf" / "convert_bags.yaml"


class DriftingPhoto:
    """640x480 crops of a photograph that drift like a slowly moving camera."""

    def __init__(self, height: int, width: int) -> None:
        with cbook.get_sample_data("grace_hopper.jpg") as f:
            photo = cv2.imdecode(np.frombuffer(f.read(), np.uint8), cv2.IMREAD_COLOR)
        size = (int(width * 1.25), int(height * 1.25))
        self.photo = cv2.resize(photo[..., ::-1], size, interpolation=cv2.INTER_CUBIC)
        self.height, self.width = height, width

    def __call__(self, camera_number: int, frame_index: int) -> np.ndarray:
        phase = 0.02 * frame_index + 2.0 * camera_number
        spare_y, spare_x = self.photo.shape[0] - self.height, self.photo.shape[1] - self.width
        y = int((0.5 + 0.5 * np.sin(phase)) * spare_y)
        x = int((0.5 + 0.5 * np.cos(0.7 * phase)) * spare_x)
        return np.ascontiguousarray(self.photo[y : y + self.height, x : x + self.width])


def spec() -> ConversionSpec:
    cfg = OmegaConf.load(CONFIG)
    cfg.wrench = {"left": "/left/wrench", "right": "/right/wrench"}
    cfg.commanded.topics = ["/lbr/command/joint_states"]
    return ConversionSpec.from_config(cfg)


def bench(image_format: str, storage: str, duration_s: float, folder: Path) -> None:
    bag = folder / f"bag_{image_format}_{storage}"
    started = time.perf_counter()
    write_synthetic_bag(
        bag,
        storage=storage,
        duration_s=duration_s,
        image_shape=(480, 640),
        image_formats=image_format,
        joint_rate_hz=200.0,
        camera_rate_hz=30.0,
        frame_source=DriftingPhoto(480, 640),
    )
    write_s = time.perf_counter() - started
    size_mb = sum(p.stat().st_size for p in bag.iterdir()) / 1e6

    started = time.perf_counter()
    episode = read_episode(bag, spec())
    read_s = time.perf_counter() - started

    started = time.perf_counter()
    summary = convert_bags(bag, folder / f"ds_{image_format}_{storage}.zarr", spec(), False)
    convert_s = time.perf_counter() - started
    buffer = ReplayBuffer.open(folder / f"ds_{image_format}_{storage}.zarr")
    assert buffer.n_steps == episode.n_steps == summary.converted[0]["n_steps"]
    recorded_s = episode.n_steps / spec().rate_hz
    print(
        f"{image_format:>5} {storage:>7}: bag {size_mb:7.0f} MB ({duration_s:.0f} s recorded, "
        f"written in {write_s:5.1f} s) | convert {convert_s:5.2f} s = "
        f"{recorded_s / convert_s:5.2f} recorded s per wall s | read+align+decode alone "
        f"{read_s:5.2f} s = {recorded_s / read_s:5.2f} | {episode.n_steps} steps"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="recorded seconds")
    parser.add_argument("--formats", nargs="+", default=["rgb8", "jpeg"])
    parser.add_argument("--storage", default="sqlite3", choices=["sqlite3", "mcap"])
    parser.add_argument("--quick", action="store_true", help="a 5 s recording")
    args = parser.parse_args()
    duration = 5.0 if args.quick else args.duration
    print(
        f"3 cameras 640x480 @ 30 FPS, joint states @ 200 Hz -> 10 Hz, 240x320 ({cv2.__name__}"
        f" threads: {cv2.getNumThreads()})"
    )
    with tempfile.TemporaryDirectory(prefix="bench_convert_bags_") as folder:
        for image_format in args.formats:
            bench(image_format, args.storage, duration, Path(folder))


if __name__ == "__main__":
    main()
