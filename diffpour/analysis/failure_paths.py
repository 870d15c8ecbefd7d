"""Each failed trial's path to its failure, plotted from an evaluation log.

    python -m diffpour.analysis.failure_paths EVAL_LOG [out=FILE.png]

``EVAL_LOG`` is an ``eval_log.json`` written with ``task.eval_runner.keep_failure_poses=true``
(each failed trial's ``failure.poses``). One row of panels per failed trial, over its steps:
the source's tilt, its mouth's height above the target's rim and its distance from the
target's axis, with the step each subtask was first reached and the failure's step marked.
A stalled policy (a timeout) shows as flat lines; a carry that strikes the rim as the height
reaching 0 before any tilt. ``out`` defaults to ``failure_paths.png`` beside the log.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from diffpour.common.cli import parse_path_and_options, run_command  # noqa: E402
from diffpour.env_runner.failure_diagnostics import POSE_KEYS  # noqa: E402

OPTIONS = ("out",)
# (title, column of a kept pose row [step, *POSE_KEYS, grains], scale)
PANELS = tuple(
    (title, 1 + POSE_KEYS.index(key), scale)
    for title, key, scale in (("tilt [deg]", "tilt_deg", 1.0),
                              ("mouth above rim [cm]", "mouth_above_rim", 100.0),
                              ("mouth from axis [cm]", "mouth_axis_distance", 100.0))
)


def failed_paths(log: dict) -> list[dict]:
    """The failed trials of ``log`` with their kept poses; a clear error if none were kept."""
    failed = [t for t in log.get("trials", []) if t.get("failure")]
    if not failed:
        raise ValueError("the log has no failed trial")
    missing = [t["seed"] for t in failed if "poses" not in t["failure"]]
    if missing:
        raise ValueError(
            f"failed trials (seeds {missing}) have no kept poses: evaluate with "
            "task.eval_runner.keep_failure_poses=true"
        )
    return failed


def plot_failure_paths(trials: Sequence[dict], out: Path) -> Path:
    fig, axes = plt.subplots(len(trials), len(PANELS), figsize=(12, 1.9 * len(trials)),
                             squeeze=False, sharex=True)
    for row, trial in zip(axes, trials, strict=True):
        failure = trial["failure"]
        poses = np.asarray(failure["poses"], dtype=float)
        for ax, (title, column, scale) in zip(row, PANELS, strict=True):
            ax.plot(poses[:, 0], poses[:, column] * scale, lw=0.8)
            for name, step in failure.get("reached", {}).items():
                ax.axvline(step, color="0.6", lw=0.6, ls=":")
                ax.text(step, 1.0, name, rotation=90, fontsize=6, va="top",
                        transform=ax.get_xaxis_transform())
            ax.axvline(failure["step"], color="tab:red", lw=0.8)
            ax.set_title(title, fontsize=8)
            ax.tick_params(labelsize=7)
        row[0].set_ylabel(f"{trial['seed']}\n{failure['failure_mode']}/{failure['stage']}",
                          fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("step", fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def _run(argv: list[str]) -> str:
    path, opts, _ = parse_path_and_options(argv, OPTIONS)
    log_path = Path(path)
    trials = failed_paths(json.loads(log_path.read_text(encoding="utf-8")))
    out = Path(opts.get("out", log_path.parent / "failure_paths.png"))
    plot_failure_paths(trials, out)
    return f"{len(trials)} failed trials -> {out}"


def main(argv: Sequence[str] | None = None) -> int:
    return run_command("failure_paths", __doc__, argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())
