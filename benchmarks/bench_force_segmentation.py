"""Event-time error of the torque segmentation against the simulator's ground-truth phases.

    python benchmarks/bench_force_segmentation.py [--dataset PATH] [--n-episodes 30]

Uses the simulated dataset at --dataset (collected with the scripted expert when missing) and
prints, per detector and event, the median and 90th-percentile |t_detected - t_true| over the
episodes and how many events were found: the torque-peak detectors (joint 7, joint 6,
multi-joint) and method progress (the poured fraction, conf/segment.yaml's progress block),
against the targets (median <= 0.3 s, p90 <= 1.0 s for every event).
"""

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.demo_data import ensure_demo_dataset
from diffpour.force.evaluation import segmentation_errors
from diffpour.force.segmentation import EVENT_NAMES, SegmentationConfig

REPO = Path(__file__).resolve().parents[1]
TARGET_MEDIAN_S, TARGET_P90_S = 0.3, 1.0


def _fmt(value: float | None) -> str:
    return f"{value:8.2f}" if value is not None else f"{'-':>8s}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=str(REPO / "data" / "bench_force_sim.zarr"))
    parser.add_argument("--n-episodes", type=int, default=30)
    parser.add_argument("--workers", type=int, default=1, help="collection processes")
    parser.add_argument("--joints", type=int, nargs="+", default=[7, 6],
                        help="joints for the single-joint detector (the config's arm)")
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args()
    path, made_by = ensure_demo_dataset(args.dataset, args.n_episodes, source="sim", seed=1000,
                                        n_workers=args.workers, cameras=False, top_up=True)
    rb = ReplayBuffer.open(path, mode="r")
    conf = OmegaConf.load(REPO / "conf" / "segment.yaml")
    cfg = SegmentationConfig.from_mapping(OmegaConf.to_container(conf.segmentation))
    idle = list(conf.ground_truth.idle_phases)
    pour = list(conf.ground_truth.pour_phases)
    print(f"dataset {path} ({made_by}): {rb.n_episodes} episodes; ground truth idle={idle} "
          f"pour={pour}")
    report = {"dataset": str(path), "n_episodes": rb.n_episodes, "methods": {}}
    variants = [(f"joint {j}", "joint", dataclasses.replace(cfg, joint=j)) for j in args.joints]
    variants += [("multi_joint", "multi_joint", cfg), ("progress", "progress", cfg)]
    progress = OmegaConf.to_container(conf.progress)
    for label, method, variant_cfg in variants:
        errors = segmentation_errors(rb, variant_cfg, method, idle, pour, progress=progress)
        report["methods"][label] = {}
        print(f"\n{label}: event-time error [s] over {len(errors)} episodes")
        print(f"  {'event':14s} {'found':>7s} {'median':>8s} {'p90':>8s} {'max':>8s}")
        for k, name in enumerate(EVENT_NAMES):
            col = errors[:, k]
            ok = col[np.isfinite(col)]
            stats = {
                "found": int(len(ok)),
                "median_s": float(np.median(ok)) if len(ok) else None,
                "p90_s": float(np.percentile(ok, 90)) if len(ok) else None,
                "max_s": float(np.max(ok)) if len(ok) else None,
            }
            report["methods"][label][name] = stats
            met = (len(ok) == len(col) and stats["median_s"] <= TARGET_MEDIAN_S
                   and stats["p90_s"] <= TARGET_P90_S)
            stats["meets_target"] = bool(met)
            print(f"  {name:14s} {stats['found']:>3d}/{len(col):<3d} "
                  f"{_fmt(stats['median_s'])} {_fmt(stats['p90_s'])} {_fmt(stats['max_s'])}"
                  f"  {'target met' if met else ''}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
