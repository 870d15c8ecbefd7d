"""Command line: key events of every demonstration of a dataset.

    python -m diffpour.force.segment_dataset dataset=data/sim_pouring.zarr [method=joint]

Writes, under the output directory, ``events/episode_XXXX.json`` (events, phases and, where
the dataset has ``data/phase``, the ground truth and the event-time errors),
``plots/episode_XXXX.png`` and ``events.json`` with all episodes and the error summary.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import hydra  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402
from tqdm import tqdm  # noqa: E402

from diffpour.common.atomic_write import atomic_write_json  # noqa: E402
from diffpour.common.replay_buffer import ReplayBuffer  # noqa: E402
from diffpour.force.evaluation import progress_config_for  # noqa: E402
from diffpour.force.ground_truth import (  # noqa: E402
    event_time_errors,
    ground_truth_events,
    resolve_phase_ids,
)
from diffpour.force.plots import plot_key_events  # noqa: E402
from diffpour.force.segmentation import (  # noqa: E402
    SegmentationConfig,
    check_method,
    config_dict,
    episode_keys,
    segment_episode,
)


def error_summary(errors: np.ndarray, names) -> dict:
    """Median / 90th percentile / max event-time error [s] per event over episodes."""
    summary = {}
    for k, name in enumerate(names):
        column = errors[:, k] if len(errors) else np.array([])
        valid = column[np.isfinite(column)]
        summary[name] = {
            "n_found": int(len(valid)),
            "n_episodes": int(len(column)),
            "median_s": float(np.median(valid)) if len(valid) else None,
            "p90_s": float(np.percentile(valid, 90)) if len(valid) else None,
            "max_s": float(np.max(valid)) if len(valid) else None,
        }
    return summary


def run_segmentation(cfg: DictConfig | dict, output_dir: str | Path) -> dict:
    """Segment the dataset's episodes, write JSON and plots under ``output_dir``; returns the
    summary written to ``events.json``."""
    cfg = OmegaConf.create(cfg) if isinstance(cfg, dict) else cfg
    dataset = Path(str(cfg.dataset))
    if not dataset.exists():
        raise FileNotFoundError(f"segment: dataset {dataset} does not exist")
    rb = ReplayBuffer.open(dataset, mode="r")
    seg_cfg = SegmentationConfig.from_mapping(OmegaConf.to_container(cfg.segmentation))
    episodes = (list(range(rb.n_episodes)) if cfg.get("episodes") is None
                else [int(i) for i in cfg.episodes])
    bad = [i for i in episodes if not 0 <= i < rb.n_episodes]
    if bad:
        raise ValueError(f"segment: episodes {bad} are not in {dataset} "
                         f"({rb.n_episodes} episodes)")
    has_truth = "phase" in rb
    truth_cfg = cfg.get("ground_truth") or {}
    phase_names = rb.attrs.get("phase_names")
    if has_truth:
        idle = resolve_phase_ids(list(truth_cfg.get("idle_phases", [])), phase_names)
        pour = resolve_phase_ids(list(truth_cfg.get("pour_phases", [])), phase_names)
    method = check_method(str(cfg.method))
    tracker = (progress_config_for(rb, OmegaConf.to_container(cfg.progress))
               if method == "progress" else None)
    keys = [k for k in episode_keys(method) + ["phase"] if k in rb]
    out = Path(output_dir)
    records, errors = [], []
    for i in tqdm(episodes, desc="segment", unit="episode"):
        episode = rb.get_episode(i, keys=keys)
        seg = segment_episode(episode, seg_cfg, method, i, tracker)
        record = seg.to_dict()
        truth = None
        if has_truth:
            truth = ground_truth_events(episode["phase"], seg.timestamps, idle, pour,
                                        seg_cfg.default_dt)
            error = event_time_errors(seg.events, truth) if seg_cfg.n_events == 3 else None
            record["ground_truth"] = truth.to_dict()
            if error is not None:
                errors.append(error)
                record["error_s"] = {n: (float(e) if np.isfinite(e) else None)
                                     for n, e in zip(truth.names, error, strict=True)}
        atomic_write_json(out / "events" / f"episode_{i:04d}.json", record)
        if cfg.get("plot", True):
            fig = plot_key_events(seg, episode["joint_torque"], seg_cfg.arm, seg_cfg.joint,
                                  truth, episode.get("phase"), title=f"episode {i}")
            (out / "plots").mkdir(parents=True, exist_ok=True)
            fig.savefig(out / "plots" / f"episode_{i:04d}.png", dpi=80)
            plt.close(fig)
        records.append(record)
    summary = {
        "dataset": str(dataset),
        "method": str(cfg.method),
        "config": config_dict(seg_cfg),
        "episodes": records,
    }
    if errors:
        summary["event_time_error"] = error_summary(np.array(errors), ("motion_onset",
                                                    "pour_start", "pour_end"))
    atomic_write_json(out / "events.json", summary)
    return summary


@hydra.main(config_path="../../conf", config_name="segment", version_base=None)
def main(cfg: DictConfig) -> None:
    if cfg.output_dir is not None:
        output_dir = cfg.output_dir
    else:
        output_dir = hydra.core.hydra_config.HydraConfig.get().runtime.output_dir
    summary = run_segmentation(cfg, output_dir)
    print(f"segmented {len(summary['episodes'])} episodes -> {output_dir}")
    for name, stats in summary.get("event_time_error", {}).items():
        if stats["median_s"] is not None:
            print(f"  {name}: median error {stats['median_s']:.2f} s, "
                  f"p90 {stats['p90_s']:.2f} s ({stats['n_found']}/{stats['n_episodes']} found)")


if __name__ == "__main__":
    main()
