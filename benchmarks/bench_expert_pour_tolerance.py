"""How much command error the expert's carry and pour tolerate, and which change to the
demonstrated pour would tolerate more: the scripted expert's success when its left arm's
commands are disturbed while it carries and pours, for what-if variants of its pour geometry
and of the grains.

    python benchmarks/bench_expert_pour_tolerance.py --seeds 300-339 --std 0.01,0.02 \
        --json reports/expert_pour_tolerance.json
    python benchmarks/bench_expert_pour_tolerance.py --variants base,rim15,lip_centred --std 0.01

A trained policy's chunks miss the demonstrated joint targets by about 0.02 rad; this asks
what an error of that size does to the demonstrator itself. Every seed runs once with an
Ornstein-Uhlenbeck offset per joint on the left arm's commands in ``--phases``
(``diffpour.sim.perturbation``; the expert does not correct it); success is the collector's
(every grain in the target, none spilled, both arms home, no failure before, the source not
shoved before the left grasp). Each variant patches the expert (``diffpour.sim.expert``: a
module constant, or a style parameter's sampling range, mapped linearly so every seed keeps
its draw's place in the range) or the grains' contact model in the worker processes only,
or sets the environment's own options (``PouringEnvConfig``); the library is left as it is.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import time
from collections import Counter

from diffpour.sim.collect import SIM_VERSION

VARIANTS = {
    "base": {},
    # The source's near wall 15 mm above the rim while it tilts (25 mm).
    "rim15": {"consts": {"RIM_MARGIN": 0.015}},
    # The lip over the target's axis (8-18 mm towards the source).
    "lip_centred": {"params": {"lip_offset": (-0.004, 0.004)}},
    # The lip further towards the source.
    "lip_near": {"params": {"lip_offset": (0.018, 0.028)}},
    # The lip lower once tilted past 90 degrees (12-25 mm above the rim).
    "lip_low": {"params": {"lip_height_pour": (0.006, 0.014)}},
    # Grains that resist rolling, as elongated rice does (spheres roll freely with condim 3).
    "grains_roll_resist": {"grains": {"condim": 6, "friction": (0.5, 0.005, 0.001)}},
    # Finer grains (7 mm across instead of 10), as many as fill the same volume.
    "grains_small": {"env": {"scene": {"grain_radius": 0.0035, "n_grains_max": 330},
                             "n_grains": (204, 320)}},
}


def _patch_params(ranges: dict) -> None:
    from diffpour.sim import expert

    # The expert's own ranges of the style parameters a variant may replace.
    own = {"lip_offset": expert.LIP_OFFSET_RANGE,
           "lip_height_pour": expert.LIP_HEIGHT_POUR_RANGE}
    sample = expert.ExpertParams.sample.__func__

    def patched(cls, rng):
        params = sample(cls, rng)
        moved = {}
        for name, (lo, hi) in ranges.items():
            old_lo, old_hi = own[name]
            u = (getattr(params, name) - old_lo) / (old_hi - old_lo)
            moved[name] = lo + u * (hi - lo)
        return dataclasses.replace(params, **moved)

    expert.ExpertParams.sample = classmethod(patched)


def _patch_grains(contact: dict) -> None:
    from diffpour.sim import pouring_env, scene

    def build_model(cfg=None):
        spec = scene.build_spec(cfg)
        for i in range((cfg or scene.SceneConfig()).n_grains_max):
            geom = spec.geom(f"grain{i}")
            geom.condim = contact["condim"]
            geom.friction = list(contact["friction"])
        return spec.compile()

    pouring_env.build_model = build_model


def _init(variant: dict, perturbation: dict) -> None:
    global _env, _perturbation
    from diffpour.sim import expert
    from diffpour.sim.perturbation import CommandPerturbation
    from diffpour.sim.pouring_env import PouringEnv

    for name, value in variant.get("consts", {}).items():
        setattr(expert, name, value)
    if "params" in variant:
        _patch_params(variant["params"])
    if "grains" in variant:
        _patch_grains(variant["grains"])
    _env = PouringEnv(cameras=[], **variant.get("env", {}))
    _perturbation = CommandPerturbation(**perturbation)


def _run(seed: int) -> tuple[int, bool, str, int]:
    from diffpour.sim.collect import shoved_the_source
    from diffpour.sim.expert import run_expert_episode

    success, info, steps = run_expert_episode(_env, seed=seed, perturbation=_perturbation)
    mode = info["failure_mode"]
    if success and shoved_the_source(steps, _perturbation):
        success, mode = False, "source_pushed"
    return seed, bool(success), mode, int(info["grains"]["spilled"])


def run_setting(name: str, seeds: range, perturbation: dict, workers: int) -> dict:
    start = time.perf_counter()
    with mp.get_context("spawn").Pool(workers, initializer=_init,
                                      initargs=(VARIANTS[name], perturbation)) as pool:
        results = pool.map(_run, seeds, chunksize=1)
    failed = [r for r in results if not r[1]]
    return {"variant": name, "patch": VARIANTS[name], "std": perturbation["std"],
            "seeds": len(results),
            "succeeded": len(results) - len(failed),
            "failure_modes": dict(Counter(r[2] for r in failed)),
            "failed_seeds": [r[0] for r in failed],
            "seconds": round(time.perf_counter() - start, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--variants", default="base", help="comma-separated: "
                        + ", ".join(VARIANTS))
    parser.add_argument("--seeds", default="300-339", help="first-last, inclusive")
    parser.add_argument("--std", default="0.01,0.02", help="[rad], comma-separated")
    parser.add_argument("--time-constant", type=float, default=0.5)
    parser.add_argument("--phases", default="APPROACH,POUR,WAIT,UPRIGHT")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    first, last = (int(v) for v in args.seeds.split("-"))
    report = {"sim_version": SIM_VERSION, "seeds": args.seeds, "phases": args.phases.split(","),
              "time_constant": args.time_constant, "settings": []}
    for name in names:
        for std in (float(v) for v in args.std.split(",")):
            perturbation = {"std": std, "time_constant": args.time_constant,
                            "phases": report["phases"]}
            row = run_setting(name, range(first, last + 1), perturbation, args.workers)
            print(f"{name}, std {std}: {row['succeeded']} of {row['seeds']} succeeded, "
                  f"failures {row['failure_modes'] or 'none'} ({row['seconds']} s)", flush=True)
            report["settings"].append(row)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
