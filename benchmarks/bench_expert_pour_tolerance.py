"""How much command error the expert's carry and pour tolerate: the failure modes of the
scripted expert when its left arm's commands are disturbed while it carries and pours.

    python benchmarks/bench_expert_pour_tolerance.py --seeds 300-339 --std 0.01,0.02 \
        --json reports/expert_pour_tolerance.json

A trained policy's chunks miss the demonstrated joint targets by about 0.02 rad; this asks
what an error of that size does to the demonstrator itself. Each setting collects the seeds
(one attempt each) with ``perturbation={std, time_constant, phases}`` into a temporary store
through ``collect_demonstrations``, so success and the failure modes are the collection's
own; the offsets are an Ornstein-Uhlenbeck walk per joint (``diffpour.sim.perturbation``)
and the expert does not correct them. Uses ``--workers`` processes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from diffpour.sim.collect import SIM_VERSION, collect_demonstrations


def run_setting(seeds: tuple[int, int], std: float, time_constant: float,
                phases: list[str], workers: int) -> dict:
    first, last = seeds
    n = last - first + 1
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        summary = collect_demonstrations(
            Path(tmp) / "store.zarr", n_episodes=n, seed_offset=first, n_workers=workers,
            max_attempts=n, env_kwargs={"cameras": []}, progress=False,
            perturbation={"std": std, "time_constant": time_constant, "phases": phases})
    return {"std": std, "seeds": n, "succeeded": summary["added"],
            "failure_modes": summary["failure_modes"],
            "seconds": round(time.perf_counter() - start, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="300-339", help="first-last, inclusive")
    parser.add_argument("--std", default="0.01,0.02", help="[rad], comma-separated")
    parser.add_argument("--time-constant", type=float, default=0.5)
    parser.add_argument("--phases", default="APPROACH,POUR,WAIT,UPRIGHT")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    seeds = tuple(int(v) for v in args.seeds.split("-"))
    phases = args.phases.split(",")
    report = {"sim_version": SIM_VERSION, "seeds": args.seeds, "phases": phases,
              "time_constant": args.time_constant, "settings": []}
    for std in (float(v) for v in args.std.split(",")):
        row = run_setting(seeds, std, args.time_constant, phases, args.workers)
        print(f"std {std}: {row['succeeded']} of {row['seeds']} succeeded, "
              f"failures {row['failure_modes'] or 'none'} ({row['seconds']} s)", flush=True)
        report["settings"].append(row)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
