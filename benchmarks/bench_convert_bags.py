"""Speed of ROS 2 bag → zarr conversion, in recorded seconds per wall-clock second.

Writes a recording like the lab's into a temporary folder (three 640x480 cameras at 30 FPS,
joint states of both arms, gripper commands, and wrenches and commanded joint positions, or
with ``--layout lbr_namespaced`` two lbr_fri_ros2_stack arms with their LBRState) with
natural-image frames, so codec costs are those of camera footage, then converts it with the
shipped config (10 Hz, 240x320) and reports the conversion speed, and reading the bag alone
(read + align + decode + resize); the rest is writing the dataset (JPEG-compressed frames).

Each conversion runs in a fresh Python process that imports diffpour from this checkout, or
with ``--baseline TREE`` also from another checkout (e.g. a git worktree of an earlier
commit), converting the same bag, so one run compares the two:

    .venv/bin/python benchmarks/bench_convert_bags.py                 # 20 s, raw and jpeg
    .venv/bin/python benchmarks/bench_convert_bags.py --quick         # 5 s smoke run
    .venv/bin/python benchmarks/bench_convert_bags.py --formats jpeg --storage mcap
    .venv/bin/python benchmarks/bench_convert_bags.py --layout lbr_namespaced \\
        --joint-rate 100 --formats rgb8 bgr8 jpeg --baseline ../diffpour_before
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from matplotlib import cbook
from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "conf" / "convert_bags.yaml"
LAYOUTS = ("lab", "lbr_namespaced")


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


def spec(layout: str):
    """The shipped config (this checkout's, whichever diffpour converts) for ``layout``."""
    from diffpour.real_world.bags.conversion_spec import ConversionSpec
    from diffpour.real_world.bags.synthetic import LBR_GRIPPER_JOINT

    cfg = OmegaConf.load(CONFIG)
    if layout == "lbr_namespaced":
        cfg = OmegaConf.merge(cfg, OmegaConf.load(REPO / "conf/bag_layout/lbr_namespaced.yaml"))
        for arm in ("left", "right"):
            cfg.grippers[arm].topic = f"/{arm}/gripper/joint_states"
            cfg.grippers[arm].joint_name = LBR_GRIPPER_JOINT
    else:
        cfg.wrench = {"left": "/left/wrench", "right": "/right/wrench"}
        cfg.commanded.topics = ["/lbr/command/joint_states"]
    return ConversionSpec.from_config(cfg)


def write_bag(folder: Path, image_formats: list[str], args) -> tuple[Path, float]:
    from diffpour.real_world.bags.synthetic import write_synthetic_bag

    name = "_".join(dict.fromkeys(image_formats))
    bag = folder / f"bag_{name}_{args.storage}_{args.layout}"
    namespaced = args.layout == "lbr_namespaced"
    started = time.perf_counter()
    write_synthetic_bag(
        bag,
        storage=args.storage,
        duration_s=args.duration,
        image_shape=(480, 640),
        image_formats=image_formats,
        joint_rate_hz=args.joint_rate,
        camera_rate_hz=30.0,
        frame_source=DriftingPhoto(480, 640),
        lbr_namespaces=namespaced,
        gripper_type="joint_state" if namespaced else "float64",
        with_wrench=not namespaced,
    )
    return bag, time.perf_counter() - started


def measure(bag: Path, output: Path, layout: str) -> dict:
    """Read the bag alone, then convert it; wall and CPU seconds (all threads) of each."""
    import diffpour
    from diffpour.common.replay_buffer import ReplayBuffer
    from diffpour.real_world.bags.convert import convert_bags
    from diffpour.real_world.bags.episode import read_episode

    conversion = spec(layout)
    timings = {"diffpour": str(Path(diffpour.__file__).parents[1])}
    wall, cpu = time.perf_counter(), time.process_time()
    episode = read_episode(bag, conversion)
    timings.update(read_s=time.perf_counter() - wall, read_cpu_s=time.process_time() - cpu)
    wall, cpu = time.perf_counter(), time.process_time()
    summary = convert_bags(bag, output, conversion, False)
    timings.update(convert_s=time.perf_counter() - wall, convert_cpu_s=time.process_time() - cpu)
    assert ReplayBuffer.open(output).n_steps == episode.n_steps == summary.converted[0]["n_steps"]
    timings.update(n_steps=episode.n_steps, recorded_s=episode.n_steps / conversion.rate_hz)
    return timings


def measure_in(tree: Path, bag: Path, layout: str, output: Path) -> dict:
    """:func:`measure` in a fresh process that imports diffpour from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    command = [sys.executable, __file__, "--measure", str(bag), str(output), "--layout", layout]
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if done.returncode:
        sys.exit(f"conversion with {tree} failed:\n{done.stderr}")
    return json.loads(done.stdout.splitlines()[-1])


def report(label: str, t: dict) -> str:
    recorded = t["recorded_s"]
    return (
        f"  {label:>8}: convert {t['convert_s']:6.2f} s = {recorded / t['convert_s']:5.2f} "
        f"recorded s per wall s (CPU {t['convert_cpu_s']:6.2f} s) | read+align+decode alone "
        f"{t['read_s']:6.2f} s = {recorded / t['read_s']:5.2f} (CPU {t['read_cpu_s']:6.2f} s) "
        f"| {t['n_steps']} steps | diffpour from {t['diffpour']}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="recorded seconds")
    parser.add_argument(
        "--formats",
        nargs="+",
        default=["rgb8", "jpeg"],
        help="one bag per format; 'mixed' records rgb8, bgr8 and jpeg on the three cameras",
    )
    parser.add_argument("--storage", default="sqlite3", choices=["sqlite3", "mcap"])
    parser.add_argument("--layout", default="lab", choices=LAYOUTS)
    parser.add_argument("--joint-rate", type=float, default=200.0, help="joint states, Hz")
    parser.add_argument("--quick", action="store_true", help="a 5 s recording")
    parser.add_argument("--baseline", type=Path, help="another checkout to convert with")
    parser.add_argument("--measure", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure:  # the child process of measure_in
        print(json.dumps(measure(*args.measure, args.layout)))
        return
    # This checkout's diffpour writes the bags, whichever one the environment has installed
    # (diffpour is imported inside the functions, after this).
    sys.path.insert(0, str(REPO))
    args.duration = duration = 5.0 if args.quick else args.duration
    print(
        f"3 cameras 640x480 @ 30 FPS, joint states @ {args.joint_rate:.0f} Hz -> 10 Hz, 240x320, "
        f"{args.layout} layout, {args.storage} ({cv2.__name__} threads: {cv2.getNumThreads()})"
    )
    trees = {"this": REPO} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    with tempfile.TemporaryDirectory(prefix="bench_convert_bags_") as folder:
        for fmt in args.formats:
            formats = ["rgb8", "bgr8", "jpeg"] if fmt == "mixed" else [fmt] * 3
            bag, write_s = write_bag(Path(folder), formats, args)
            size_mb = sum(p.stat().st_size for p in bag.iterdir()) / 1e6
            print(f"{fmt}: {size_mb:.0f} MB bag of {duration:.0f} s, written in {write_s:.0f} s")
            for label, tree in trees.items():
                output = Path(folder) / f"ds_{bag.name}_{label}.zarr"
                print(report(label, measure_in(tree, bag, args.layout, output)), flush=True)


if __name__ == "__main__":
    main()
