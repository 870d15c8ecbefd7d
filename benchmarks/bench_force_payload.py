"""Held mass from joint torques against the simulator's grain counts, today's estimate next
to the progress tracker's (diffpour.force.progress), with the wrench-based one for reference.

    python benchmarks/bench_force_payload.py [--dataset PATH] [--n-episodes 30]
        [--interpolate-targets] [--json out.json]

The first block is today's estimate as before (the residual tau - g(q) through the TCP's
Jacobian; "+velocity" first removes a per-joint speed-proportional torque fitted on the
episode's steps before the grasp), over the left arm's pour. The second block scores both
on the same steps against the issue's targets: held mass while the container is held still
and during the pour (both arms), the poured fraction and rho (thesis equation 4.1, from the
joint torques and from the estimated wrench). The tracker replays the servo with the
settings the store recorded (``torque_recording``); ``--interpolate-targets`` collects with
PouringEnvConfig.interpolate_targets, into a store of its own. The thesis's KUKA wrench
estimate had a 21.9 % mean error on 110 g increments (Table 5.1).
"""

import argparse
import itertools
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.dataset.demo_data import ensure_demo_dataset
from diffpour.force.evaluation import (
    TODAY,
    payload_errors,
    progress_config_for,
    progress_errors,
)
from diffpour.sim.collect import TORQUE_RECORDING_KEY

REPO = Path(__file__).resolve().parents[1]
ROWS = (
    ("held_mass_error", "held mass (container + grains), joint torques"),
    ("grain_mass_error", "grain mass (>= 10 % of fill left), joint torques"),
    ("grain_mass_error_of_fill", "grain mass error / initial fill, joint torques"),
    ("increment_error", "20 g increments (Table 5.1 style), joint torques"),
    ("wrench_held_mass_error", "held mass, estimated wrench |F|/g"),
    ("wrench_increment_error", "20 g increments (Table 5.1 style), estimated wrench"),
)
# (label, target, today's value, the tracker's value, percent?); a ProgressScore in, a value
# per episode out
TARGETS = (
    ("held mass, held still, left arm", 0.05, lambda s: s.today.still[0],
     lambda s: s.held_mass.still[0], True),
    ("held mass, held still, right arm", 0.05, lambda s: s.today.still[1],
     lambda s: s.held_mass.still[1], True),
    ("held mass during the pour, left arm", 0.15, lambda s: s.today.pour[0],
     lambda s: s.held_mass.pour[0], True),
    ("held mass during the pour, right arm", 0.15, lambda s: s.today.pour[1],
     lambda s: s.held_mass.pour[1], True),
    ("grain mass during the pour (>= 10 % left)", None, lambda s: s.today.grain_pour,
     lambda s: s.held_mass.grain_pour, True),
    ("held mass during the pour, wrench |F|/g", None, lambda s: s.wrench_held_mass_pour,
     None, True),
    ("poured fraction MAE during the pour", 0.1, None, lambda s: s.poured_fraction_mae,
     False),
    ("poured fraction MAE, lift to end", None, None, lambda s: s.poured_fraction_mae_held,
     False),
    ("rho MAE (eq. 4.1): wrench | joint torques", None, lambda s: s.rho_mae_wrench,
     lambda s: s.rho_mae, False),
    ("fill mass error", None, None, lambda s: s.fill_error, True),
    ("share of the pour's steps measured, left", None, None,
     lambda s: s.measured_share_pour[0], True),
)


def _stats(values) -> dict | None:
    """Mean, median, min and max over episodes of the finite values (None: there are none)."""
    values = np.array([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if not len(values):
        return None
    return {"mean": float(values.mean()), "median": float(np.median(values)),
            "min": float(values.min()), "max": float(values.max()), "n": int(len(values))}


def _fmt(stats: dict | None, percent: bool) -> str:
    if stats is None:
        return f"{'-':>17s}"
    if percent:
        return f"{100 * stats['mean']:7.1f} /{100 * stats['median']:6.1f} %"
    return f"{stats['mean']:7.3f} /{stats['median']:6.3f}  "


def today_block(rb, episodes, idle, pour, window: int) -> dict:
    """Today's estimate as this benchmark printed it before the tracker (left arm, pour)."""
    report = {}
    for mode, compensate in itertools.product(("point", "free_com"), (False, True)):
        scores = [payload_errors(rb, i, idle, pour, mode=mode, window=window,
                                 velocity_compensation=compensate) for i in episodes]
        scores = [s for s in scores if s is not None]
        name = f"{mode}{'+velocity' if compensate else ''}"
        print(f"\ntoday, mode {name}, window {window}: {len(scores)} episodes with ground "
              "truth; relative error over the pour: mean over episodes, median, [min, max]")
        report[name] = {}
        for key, label in ROWS:
            stats = _stats([getattr(s, key) for s in scores])
            if stats is None:
                continue
            report[name][key] = stats
            print(f"  {label:52s} {100 * stats['mean']:6.1f} %  {100 * stats['median']:6.1f} %"
                  f"  [{100 * stats['min']:.1f}, {100 * stats['max']:.1f}]")
    return report


def targets_block(rb, episodes, cfg, idle, pour) -> tuple[dict, list]:
    """Today's estimate and the progress tracker's on the same steps, against the targets."""
    start = time.perf_counter()
    scores = [progress_errors(rb, i, cfg, idle, pour) for i in episodes]
    scores = [s for s in scores if s is not None]
    seconds = (time.perf_counter() - start) / max(len(scores), 1)
    print(f"\ntargets: today's estimate ({TODAY['mode']}, window {TODAY['window']}, tau - g(q))"
          f" against the progress tracker (load {cfg.load}, {cfg.mode}, window {cfg.window})"
          f" on the same steps, {len(scores)} episodes, {seconds:.0f} s per episode; mean / "
          "median over episodes")
    print(f"  {'':44s} {'target':>8s} {'today':>17s} {'tracker':>17s}")
    report = {}
    for label, target, today, new, percent in TARGETS:
        row = {"target": target,
               "today": _stats([today(s) for s in scores]) if today else None,
               "tracker": _stats([new(s) for s in scores]) if new else None}
        report[label] = row
        shown = "-" if target is None else (f"<= {100 * target:.0f} %" if percent
                                            else f"<= {target:g}")
        print(f"  {label:44s} {shown:>8s} {_fmt(row['today'], percent)} "
              f"{_fmt(row['tracker'], percent)}")
    return report, scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=str(REPO / "data" / "bench_force_sim.zarr"))
    parser.add_argument("--n-episodes", type=int, default=30,
                        help="the first N episodes (collected when the store has fewer)")
    parser.add_argument("--workers", type=int, default=1, help="collection processes")
    parser.add_argument("--window", type=int, default=5, help="today's estimate's window")
    parser.add_argument("--interpolate-targets", action="store_true",
                        help="collect with PouringEnvConfig.interpolate_targets (use another "
                             "--dataset: a store holds one setting)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    env_kwargs = {"interpolate_targets": True} if args.interpolate_targets else None
    path, made_by = ensure_demo_dataset(args.dataset, args.n_episodes, source="sim", seed=1000,
                                        n_workers=args.workers, cameras=False, top_up=True,
                                        env_kwargs=env_kwargs)
    rb = ReplayBuffer.open(path, mode="r")
    recording = rb.attrs.get(TORQUE_RECORDING_KEY)
    if recording is not None and recording["interpolate_targets"] != args.interpolate_targets:
        raise SystemExit(f"{path} was recorded with interpolate_targets="
                         f"{recording['interpolate_targets']}; pass --interpolate-targets "
                         "accordingly or another --dataset")
    episodes = range(min(args.n_episodes, rb.n_episodes))
    conf = OmegaConf.load(REPO / "conf" / "segment.yaml")
    idle, pour = list(conf.ground_truth.idle_phases), list(conf.ground_truth.pour_phases)
    # the store's recorded servo settings win over the config's; a store from before they
    # were recorded is taken at the flag's word
    overrides = {} if recording is not None else {
        "interpolate_targets": args.interpolate_targets}
    cfg = progress_config_for(rb, OmegaConf.to_container(conf.progress), **overrides)
    print(f"dataset {path} ({made_by}): {len(episodes)} of {rb.n_episodes} episodes; "
          f"torque recording {recording or 'not recorded'}")
    report = {"dataset": str(path), "n_episodes": len(episodes), "progress": cfg.to_dict(),
              "today": today_block(rb, episodes, idle, pour, args.window)}
    report["targets"], scores = targets_block(rb, episodes, cfg, idle, pour)
    report["episodes"] = [asdict(s) for s in scores]
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
