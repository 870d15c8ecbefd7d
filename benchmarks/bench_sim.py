"""Simulator benchmark: real-time factor, seconds per demonstration, expert success rate.

    python benchmarks/bench_sim.py                       # 100 seeds, 2 worker processes
    python benchmarks/bench_sim.py --n-seeds 20 --workers 1

1. Real-time factor on one core: a full scripted demonstration with physics plus the three
   camera renders at 10 Hz (240x320 by default) in this process; also physics alone.
2. The expert's success rate over ``--n-seeds`` seeds (images are not rendered there: they
   do not influence the physics), with the failure modes of the failed seeds.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from collections import Counter

import diffpour.sim  # noqa: F401  (selects headless rendering before mujoco loads)
from diffpour.sim.expert import run_expert_episode
from diffpour.sim.pouring_env import PouringEnv


def timed_demo(seed: int, cameras, size) -> dict:
    """One demonstration in this process: wall time, and CPU time of this process (the
    renderer's threads included), which is what one free core would need when the machine
    is shared."""
    env = PouringEnv(cameras=cameras, image_size=size)
    start, cpu_start = time.perf_counter(), time.process_time()
    success, info, steps = run_expert_episode(env, seed=seed)
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    sim = steps[-1]["timestamp"] + env.control_dt
    env.close()
    return {"wall_s": wall, "cpu_s": cpu, "sim_s": sim, "rtf": sim / wall,
            "rtf_cpu": sim / cpu, "success": success, "steps": len(steps)}


_env = None


def _init() -> None:
    global _env
    _env = PouringEnv(cameras=())


def _trial(seed: int) -> tuple[int, bool, str, dict]:
    success, info, _ = run_expert_episode(_env, seed=seed, record=False)
    return seed, success, info["failure_mode"], info["grains"]


def success_rate(n_seeds: int, workers: int, seed_offset: int) -> dict:
    seeds = list(range(seed_offset, seed_offset + n_seeds))
    if workers == 1:
        _init()
        results = [_trial(s) for s in seeds]
    else:
        with mp.get_context("spawn").Pool(workers, initializer=_init) as pool:
            results = list(pool.imap_unordered(_trial, seeds))
    failed = sorted((s, mode, g) for s, ok, mode, g in results if not ok)
    return {
        "n_seeds": n_seeds,
        "successes": n_seeds - len(failed),
        "success_rate": (n_seeds - len(failed)) / n_seeds,
        "failure_modes": dict(Counter(mode for _, mode, _ in failed)),
        "failed_seeds": [{"seed": s, "mode": m, "grains": g} for s, m, g in failed],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n-seeds", type=int, default=100)
    parser.add_argument("--seed-offset", type=int, default=1000,
                        help="first seed of the success-rate sweep")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--render-size", type=int, nargs=2, default=(240, 320))
    parser.add_argument("--timing-seed", type=int, default=0)
    parser.add_argument("--skip-timing", action="store_true")
    parser.add_argument("--json", type=str, default=None, help="also write the results here")
    args = parser.parse_args()

    results = {}
    if not args.skip_timing:
        size = tuple(args.render_size)
        rendered = timed_demo(args.timing_seed, ("camera_0", "camera_1", "camera_2"), size)
        physics = timed_demo(args.timing_seed, (), size)
        results["timing"] = {"rendered": rendered, "physics_only": physics,
                             "render_size": list(size)}
        print(f"demo seed {args.timing_seed}: {rendered['steps']} steps, "
              f"{rendered['sim_s']:.1f} s simulated")
        for label, r in (
            (f"physics + 3 renders {size[0]}x{size[1]} at 10 Hz", rendered),
            ("physics only", physics),
        ):
            print(f"{label}: real-time factor {r['rtf']:.2f} wall ({r['wall_s']:.1f} s per "
                  f"demonstration), {r['rtf_cpu']:.2f} per CPU second ({r['cpu_s']:.1f} s)")
        print(f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if args.n_seeds > 0:
        start = time.perf_counter()
        rate = success_rate(args.n_seeds, args.workers, args.seed_offset)
        rate["wall_s"] = time.perf_counter() - start
        results["expert"] = rate
        print(f"expert success: {rate['successes']}/{rate['n_seeds']} = "
              f"{100 * rate['success_rate']:.1f} % (seeds {args.seed_offset}.."
              f"{args.seed_offset + args.n_seeds - 1}, {rate['wall_s']:.0f} s with "
              f"{args.workers} workers); failures: {rate['failure_modes'] or 'none'}")
        for f in rate["failed_seeds"]:
            print(f"  seed {f['seed']}: {f['mode']} {f['grains']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
