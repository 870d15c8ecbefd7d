"""Collects scripted demonstrations into a ``kuka_pouring`` replay buffer.

    python -m diffpour.sim.collect n_episodes=100 output=data/sim_pouring.zarr n_workers=2

``n_episodes`` is the number of successful demonstrations the store should hold: running
the same command again after an interruption continues where it stopped (seeds already
tried, successful or not, are skipped). Failed demonstrations are not stored; the summary
says how many failed and why. Workers are separate processes, each with its own simulator.

The store's attributes record the collection (``sim_collection``: seeds tried, the seed,
fill mass [kg] and grain count of every episode, failures), the containers' masses, the
expert's phase names and the settings that shaped the joint torque (``torque_recording``:
control rate, interpolated targets, sensor noise and filter), so the force analysis needs no
replay of the simulator; a store never mixes two such settings. With ``perturbation=...`` the
commands sent are disturbed while the expert reaches (``diffpour.sim.perturbation``); the
store records each episode's settings and the offsets sent (``command_offset``).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from collections import Counter
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from diffpour.common import schema
from diffpour.common.replay_buffer import ReplayBuffer

ATTRS_KEY = "sim_collection"
TORQUE_RECORDING_KEY = "torque_recording"
# Raised whenever a change to the simulator or the expert changes the demonstrations, so a
# store never mixes episodes of two versions.
SIM_VERSION = 6  # 6: the expert carries the source higher over the target's rim (5: the solver cap)
FLOAT_KEYS = (schema.ROBOT_STATE, schema.JOINT_TORQUE, schema.EE_WRENCH, schema.ACTION,
              schema.OBJECT_STATE)

_worker_env = None
_worker_perturbation = None


def episode_arrays(steps: list[dict], cameras) -> dict[str, np.ndarray]:
    """Stacks an expert episode's per-step dicts into the dataset schema."""
    data = {cam: np.stack([s[cam] for s in steps]).astype(np.uint8) for cam in cameras}
    for key in FLOAT_KEYS:
        data[key] = np.stack([s[key] for s in steps]).astype(np.float32)
    data[schema.COMMAND_OFFSET] = np.stack([s[schema.COMMAND_OFFSET] for s in steps]).astype(
        np.float32)
    data[schema.TIMESTAMP] = np.array([s[schema.TIMESTAMP] for s in steps], dtype=np.float64)
    for key in schema.SIM_STEP_KEYS:
        data[key] = np.array([s[key] for s in steps], dtype=np.int32)
    return data


def _init_worker(env_kwargs: dict, perturbation: dict | None = None) -> None:
    global _worker_env, _worker_perturbation
    from diffpour.sim.perturbation import CommandPerturbation
    from diffpour.sim.pouring_env import PouringEnv

    _worker_env = PouringEnv(**env_kwargs)
    _worker_perturbation = None if perturbation is None else CommandPerturbation(**perturbation)


def shoved_the_source(steps: list[dict], perturbation) -> bool:
    """Whether a perturbed demonstration moved the source further than its settings allow
    before the left grasp."""
    if perturbation is None or perturbation.max_source_shift is None:
        return False
    from diffpour.sim.perturbation import steps_source_shift

    return steps_source_shift(steps) > perturbation.max_source_shift


def _run_seed(seed: int) -> dict[str, Any]:
    from diffpour.sim.expert import run_expert_episode

    env = _worker_env
    success, info, steps = run_expert_episode(env, seed=seed, perturbation=_worker_perturbation)
    failure_mode = info["failure_mode"] if not success else "none"
    if success and shoved_the_source(steps, _worker_perturbation):
        success, failure_mode = False, "source_pushed"
    result = {
        "seed": seed,
        "success": success,
        "failure_mode": failure_mode,
        "grains": info["grains"],
        "fill": {"fill_mass": float(info["fill_mass"]), "n_grains": int(info["grains"]["total"])},
        "n_steps": len(steps),
    }
    if success:
        result["data"] = episode_arrays(steps, env.config.cameras)
    return result


def _open_store(output: str | os.PathLike) -> ReplayBuffer:
    path = Path(output)
    if path.exists() and not path.is_dir():
        raise FileExistsError(f"collect: output {path} exists and is not a zarr directory")
    if path.is_dir() and any(path.iterdir()):
        return ReplayBuffer.open(path, mode="a")
    path.parent.mkdir(parents=True, exist_ok=True)
    return ReplayBuffer.create(path)


def torque_recording(env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The simulator settings that shape ``joint_torque`` (the servo's targets, the sensor's
    noise and filter): the force analysis replays the servo with them."""
    from diffpour.sim.pouring_env import PouringEnvConfig

    cfg = PouringEnvConfig(**env_kwargs)
    return {"control_hz": float(cfg.control_hz),
            "interpolate_targets": bool(cfg.interpolate_targets),
            "torque_lowpass_hz": (None if cfg.torque_lowpass_hz is None
                                  else float(cfg.torque_lowpass_hz)),
            "torque_noise_std": float(cfg.torque_noise_std)}


def recording_attrs(env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The attributes that say how to read the joint torque of a store collected with
    ``env_kwargs``: the empty containers' masses and the torque recording's settings."""
    from diffpour.sim.pouring_env import PouringEnvConfig

    scene = PouringEnvConfig(**env_kwargs).scene
    return {"source_container_mass": float(scene.source.mass),
            "target_container_mass": float(scene.target.mass),
            TORQUE_RECORDING_KEY: torque_recording(env_kwargs)}


def _describe_scene(rb: ReplayBuffer, env_kwargs: Mapping[str, Any]) -> None:
    """Constants of the collection the force analysis reads: container masses, phase names,
    the torque recording's settings."""
    from diffpour.sim.expert import Phase

    for key, value in recording_attrs(env_kwargs).items():
        rb.attrs[key] = value
    rb.attrs["phase_names"] = [phase.name for phase in Phase]


def _seeds(start: int, tried: set[int]) -> Iterator[int]:
    seed = start
    while True:
        if seed not in tried:
            yield seed
        seed += 1


def _record(rb: ReplayBuffer, state: dict, result: dict, perturbation: dict | None) -> None:
    state["tried"].append(int(result["seed"]))
    if result["success"]:
        state["episode_seeds"].append(int(result["seed"]))
        state["episode_fill"].append(result["fill"])
        state["episode_perturbation"].append(perturbation)
    else:
        state["failures"][str(result["seed"])] = result["failure_mode"]
    rb.attrs[ATTRS_KEY] = state


def perturbation_settings(perturbation: Mapping[str, Any] | None) -> dict | None:
    """The perturbation's validated settings (None: plain demonstrations)."""
    if perturbation is None:
        return None
    from diffpour.sim.perturbation import CommandPerturbation

    try:
        return CommandPerturbation(**perturbation).to_dict()
    except TypeError as err:
        raise ValueError(f"collect: perturbation {dict(perturbation)}: {err}") from None


def collect_demonstrations(
    output: str | os.PathLike,
    n_episodes: int,
    seed_offset: int = 0,
    n_workers: int = 1,
    render_size: tuple[int, int] = (240, 320),
    max_attempts: int | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    progress: bool = True,
    perturbation: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Fills the store at ``output`` up to ``n_episodes`` successful demonstrations.

    Returns a summary: episodes in the store, successes and failures of this call, the
    failure modes. ``max_attempts`` bounds the seeds tried in this call (default
    ``3 * missing + 10``). ``perturbation`` (``CommandPerturbation``'s fields) disturbs the
    commands sent (``diffpour.sim.perturbation``); a store may mix perturbed and plain
    episodes, and records each one's settings.
    """
    perturbation = perturbation_settings(perturbation)
    if n_episodes < 0:
        raise ValueError(f"collect: n_episodes must be >= 0, found {n_episodes}")
    if n_workers < 1:
        raise ValueError(f"collect: n_workers must be >= 1, found {n_workers}")
    env_kwargs = {**(env_kwargs or {}), "image_size": tuple(int(v) for v in render_size)}
    rb = _open_store(output)
    state = dict(rb.attrs.get(ATTRS_KEY, {}))
    state.setdefault("tried", [])
    state.setdefault("episode_seeds", [])
    state.setdefault("failures", {})
    state.setdefault("episode_fill", [])
    state.setdefault("episode_perturbation", [None] * len(state["episode_seeds"]))
    # A seed is recorded before its episode: an append interrupted in between leaves a seed
    # without an episode, trimmed here.
    state["episode_seeds"] = state["episode_seeds"][: rb.n_episodes]
    state["episode_fill"] = state["episode_fill"][: rb.n_episodes]
    state["episode_perturbation"] = state["episode_perturbation"][: rb.n_episodes]
    missing = max(0, n_episodes - rb.n_episodes)
    summary = {"output": str(output), "added": 0, "failed": 0, "failure_modes": {}}
    found_version = state.get("sim_version", 1)
    if rb.n_episodes > 0 and ATTRS_KEY in rb.attrs and found_version != SIM_VERSION:
        # Checked on a complete store too: a policy trained on another version's
        # demonstrations would be evaluated in a simulator they no longer match.
        raise ValueError(
            f"collect: {output} holds {rb.n_episodes} demonstrations of simulator version "
            f"{found_version}, this is version {SIM_VERSION}; collect into a new path (or "
            "delete the old store) rather than using or mixing the two."
        )
    if missing == 0:
        summary["episodes"] = rb.n_episodes
        return summary
    if rb.n_episodes > 0 and ATTRS_KEY not in rb.attrs:
        # Never mix simulated demonstrations into a store someone else recorded.
        raise ValueError(
            f"collect: {output} holds {rb.n_episodes} episodes that the simulator did not "
            f"collect (no '{ATTRS_KEY}' attribute); it needs {n_episodes}. For recorded data "
            "use task=kuka_pouring, or give the simulated task a new dataset_path."
        )
    recorded = rb.attrs.get(TORQUE_RECORDING_KEY)
    if rb.n_episodes > 0 and recorded is not None and dict(recorded) != torque_recording(
            env_kwargs):
        # The servo replay of diffpour.force needs one setting per store.
        raise ValueError(
            f"collect: {output} holds demonstrations recorded with {dict(recorded)}, this "
            f"collection would record {torque_recording(env_kwargs)}; collect into a new path."
        )
    if perturbation is not None and rb.n_episodes > 0 and schema.COMMAND_OFFSET not in rb:
        # The episodes already there sent their actions unchanged.
        rb.add_key(schema.COMMAND_OFFSET, np.zeros(schema.ACTION_DIM, dtype=np.float32))
    record_offsets = schema.COMMAND_OFFSET in rb or perturbation is not None
    state["sim_version"] = SIM_VERSION
    _describe_scene(rb, env_kwargs)
    max_attempts = max_attempts or 3 * missing + 10
    seeds = _seeds(seed_offset, set(state["tried"]))
    modes: Counter = Counter()
    bar = tqdm(total=missing, desc="demonstrations", unit="demo", disable=not progress)

    def handle(result: dict) -> None:
        if result["success"] and summary["added"] < missing:
            if not record_offsets:  # a plain store keeps its keys
                del result["data"][schema.COMMAND_OFFSET]
            # Seed first, episode second: episode_ends stays the commit point, and a seed
            # recorded for an episode that never committed is trimmed on the next open.
            _record(rb, state, result, perturbation)
            rb.add_episode(result["data"])
            summary["added"] += 1
            bar.update(1)
        elif not result["success"]:
            _record(rb, state, result, perturbation)
            summary["failed"] += 1
            modes[result["failure_mode"]] += 1
            bar.set_postfix(failed=summary["failed"])
        # else: a surplus success from a parallel worker; its seed stays untried

    attempts = [next(seeds) for _ in range(max_attempts)]
    try:
        if n_workers == 1:
            _init_worker(env_kwargs, perturbation)
            for seed in attempts:
                handle(_run_seed(seed))
                if summary["added"] >= missing:
                    break
        else:
            ctx = mp.get_context("spawn")  # a forked EGL context is not usable
            with ctx.Pool(n_workers, initializer=_init_worker,
                          initargs=(env_kwargs, perturbation)) as pool:
                for result in pool.imap_unordered(_run_seed, attempts):
                    handle(result)
                    if summary["added"] >= missing:
                        pool.terminate()
                        break
    finally:
        bar.close()
    summary["episodes"] = rb.n_episodes
    summary["failure_modes"] = dict(modes)
    if summary["added"] < missing:
        summary["warning"] = (
            f"only {summary['added']} of {missing} demonstrations after {max_attempts} seeds"
        )
    return summary


def _main() -> None:
    import hydra
    from omegaconf import DictConfig, OmegaConf

    @hydra.main(version_base=None, config_path="../../conf", config_name="collect")
    def main(cfg: DictConfig) -> None:
        logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL's start-up notes
        env_kwargs = OmegaConf.to_container(cfg.env, resolve=True) if cfg.get("env") else {}
        summary = collect_demonstrations(
            output=hydra.utils.to_absolute_path(cfg.output),
            n_episodes=int(cfg.n_episodes),
            seed_offset=int(cfg.seed_offset),
            n_workers=int(cfg.n_workers),
            render_size=tuple(cfg.render_size),
            max_attempts=cfg.get("max_attempts"),
            env_kwargs=env_kwargs,
            perturbation=(OmegaConf.to_container(cfg.perturbation, resolve=True)
                          if cfg.get("perturbation") else None),
        )
        print(
            f"{summary['output']}: {summary['episodes']} demonstrations "
            f"(+{summary['added']} now, {summary['failed']} failed: "
            f"{summary['failure_modes'] or 'none'})"
        )
        if "warning" in summary:
            print(f"warning: {summary['warning']}")

    main()


if __name__ == "__main__":
    _main()
