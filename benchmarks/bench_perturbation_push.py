"""How often a perturbed demonstration shoves the source before the left grasp, per setting.

    python benchmarks/bench_perturbation_push.py --seeds 100-119 --fade 0 \
        --json reports/perturbation_push_fade0.json     # and --fade 0.08 (..._fade008.json)

Runs the scripted expert with ``CommandPerturbation(std, time_constant, fade_distance=F)`` on
each seed for each fade F, and reports how many demonstrations succeeded, how far the source
moved on the table before the left grasp (``steps_source_shift``), and how many a
collection with ``max_source_shift`` would keep. Seeds run one after another in one process.
"""

from __future__ import annotations

import argparse
import json

import diffpour.sim  # noqa: F401  (selects headless rendering before mujoco loads)
from diffpour.sim.expert import run_expert_episode
from diffpour.sim.perturbation import CommandPerturbation, steps_source_shift
from diffpour.sim.pouring_env import PouringEnv


def run_seed(env: PouringEnv, seed: int, perturbation: CommandPerturbation) -> dict:
    success, info, steps = run_expert_episode(env, seed, perturbation=perturbation)
    return {"seed": seed, "success": success, "failure_mode": info["failure_mode"],
            "shift_mm": round(1e3 * steps_source_shift(steps), 1)}


def summarize(rows: list[dict], max_shift_mm: float) -> dict:
    shifts = sorted(r["shift_mm"] for r in rows if r["success"])
    return {"seeds": len(rows), "succeeded": len(shifts),
            "kept": sum(s <= max_shift_mm for s in shifts),
            "median_shift_mm": shifts[len(shifts) // 2] if shifts else None,
            "over_10mm": sum(s > 10.0 for s in shifts)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="100-119", help="first-last, inclusive")
    parser.add_argument("--fade", default="0,0.08", help="fade distances [m], comma-separated")
    parser.add_argument("--std", type=float, default=0.03)
    parser.add_argument("--time-constant", type=float, default=0.5)
    parser.add_argument("--max-shift-mm", type=float, default=5.0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    first, last = (int(v) for v in args.seeds.split("-"))
    env = PouringEnv(cameras=())
    report = {"std": args.std, "time_constant": args.time_constant, "seeds": args.seeds,
              "max_shift_mm": args.max_shift_mm, "settings": {}}
    for fade in (float(v) for v in args.fade.split(",")):
        perturbation = CommandPerturbation(std=args.std, time_constant=args.time_constant,
                                           fade_distance=fade, max_source_shift=None)
        rows = [run_seed(env, seed, perturbation) for seed in range(first, last + 1)]
        summary = summarize(rows, args.max_shift_mm)
        print(f"fade_distance {fade}: {summary}", flush=True)
        report["settings"][f"fade_distance={fade}"] = {**summary, "per_seed": rows}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
