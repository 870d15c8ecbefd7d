"""Held mass from joint torques (residual through the Jacobian) against the true grain mass
during the pour of simulated demonstrations, next to the wrench-based estimate.

    python benchmarks/bench_force_payload.py [--dataset PATH] [--n-episodes 30]

The thesis's KUKA wrench estimate had a 21.9 % mean error on 110 g increments (Table 5.1).
"+velocity" first removes a per-joint speed-proportional torque fitted on the episode's steps
before the grasp.
"""

import argparse
import itertools
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.demo_data import ensure_demo_dataset
from diffpour.force.evaluation import payload_errors

REPO = Path(__file__).resolve().parents[1]
ROWS = (
    ("held_mass_error", "held mass (container + grains), joint torques"),
    ("grain_mass_error", "grain mass (>= 10 % of fill left), joint torques"),
    ("grain_mass_error_of_fill", "grain mass error / initial fill, joint torques"),
    ("increment_error", "20 g increments (Table 5.1 style), joint torques"),
    ("wrench_held_mass_error", "held mass, estimated wrench |F|/g"),
    ("wrench_increment_error", "20 g increments (Table 5.1 style), estimated wrench"),
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=str(REPO / "data" / "bench_force_sim.zarr"))
    parser.add_argument("--n-episodes", type=int, default=30)
    parser.add_argument("--workers", type=int, default=1, help="collection processes")
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    path, made_by = ensure_demo_dataset(args.dataset, args.n_episodes, source="sim", seed=1000,
                                        n_workers=args.workers, cameras=False, top_up=True)
    rb = ReplayBuffer.open(path, mode="r")
    conf = OmegaConf.load(REPO / "conf" / "segment.yaml")
    idle, pour = list(conf.ground_truth.idle_phases), list(conf.ground_truth.pour_phases)
    print(f"dataset {path} ({made_by}): {rb.n_episodes} episodes")
    report = {"dataset": str(path), "modes": {}}
    for mode, compensate in itertools.product(("point", "free_com"), (False, True)):
        scores = [payload_errors(rb, i, idle, pour, mode=mode, window=args.window,
                                 velocity_compensation=compensate)
                  for i in range(rb.n_episodes)]
        scores = [s for s in scores if s is not None]
        name = f"{mode}{'+velocity' if compensate else ''}"
        print(f"\nmode {name}, window {args.window}: {len(scores)} episodes with ground truth; "
              "relative error over the pour: mean over episodes, median, [min, max]")
        report["modes"][name] = {}
        for key, label in ROWS:
            values = np.array([getattr(s, key) for s in scores], dtype=float)
            values = values[np.isfinite(values)]
            if not len(values):
                continue
            report["modes"][name][key] = {"mean": float(values.mean()),
                                          "median": float(np.median(values)),
                                          "min": float(values.min()),
                                          "max": float(values.max()), "n": int(len(values))}
            print(f"  {label:52s} {100 * values.mean():6.1f} %  {100 * np.median(values):6.1f} %"
                  f"  [{100 * values.min():.1f}, {100 * values.max():.1f}]")
        report["modes"][name]["episodes"] = [asdict(s) for s in scores]
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
