"""Combined report over the runs of a sweep: Table 5.2 rows, failure modes and a bar chart.

A sweep directory is what ``python train.py -m ...`` writes: one run directory per job,
named after its overrides (``obs=single_view``, ``n_obs_steps=2``, ...). Each run's
evaluation log (``eval_log.json`` with per-trial outcomes) becomes one row.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from diffpour.analysis.subtask_report import (  # noqa: E402
    SUBTASK_TITLES,
    SUBTASKS,
    failure_mode_counts,
    format_failure_table,
    format_subtask_table,
    subtask_counts,
)

CHECKPOINT_NAME = "latest.ckpt"


def find_sweep_runs(sweep_dir: str | os.PathLike) -> dict[str, Path]:
    """Run label -> checkpoint, for every run directory of the sweep that has a checkpoint."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise FileNotFoundError(f"sweep directory {sweep_dir} does not exist")
    checkpoints = sorted(sweep_dir.glob(f"*/checkpoints/{CHECKPOINT_NAME}"))
    if not checkpoints:
        found = sorted(p.name for p in sweep_dir.iterdir())
        raise FileNotFoundError(
            f"no run with checkpoints/{CHECKPOINT_NAME} under {sweep_dir}; found {found}"
        )
    labels = run_labels([ckpt.parent.parent.name for ckpt in checkpoints])
    return dict(zip(labels, checkpoints, strict=True))


def run_labels(names: Sequence[str], sep: str = "__") -> list[str]:
    """Run directory names without the overrides every run shares.

    ``+experiment-tiny__obs-single_view`` and ``+experiment-tiny__obs-multi_view`` become
    ``obs-single_view`` and ``obs-multi_view``: the row says what the sweep varied.
    """
    parts = [name.split(sep) for name in names]
    shared = set.intersection(*(set(p) for p in parts)) if len(parts) > 1 else set()
    labels = [sep.join(t for t in p if t not in shared) or name for p, name in zip(
        parts, names, strict=True)]
    return labels if len(set(labels)) == len(labels) else list(names)


def plot_subtask_bars(rows: Mapping[str, Sequence[Mapping]], path: Path) -> None:
    """Grouped bars: subtask success rate per run."""
    labels = list(rows)
    x = np.arange(len(SUBTASKS))
    width = 0.8 / max(1, len(labels))
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(SUBTASKS), 4))
    for i, label in enumerate(labels):
        trials = rows[label]
        counts = subtask_counts(trials)
        rates = [counts[s] / max(1, len(trials)) for s in SUBTASKS]
        ax.bar(x + (i - (len(labels) - 1) / 2) * width, rates, width, label=label)
    ax.set_xticks(x, [SUBTASK_TITLES[s] for s in SUBTASKS])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_ablation_report(
    rows: Mapping[str, Sequence[Mapping]], output_dir: str | os.PathLike
) -> dict[str, Path]:
    """Write the combined table (markdown), failure modes, bar chart and a JSON summary."""
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "table": output_dir / "ablation_table.md",
        "chart": output_dir / "ablation_subtasks.png",
        "json": output_dir / "ablation.json",
    }
    table = "## Subtask success\n\n" + format_subtask_table(rows, label="Run")
    table += "\n## Failure modes\n\n" + format_failure_table(rows, label="Run")
    paths["table"].write_text(table, encoding="utf-8")
    plot_subtask_bars(rows, paths["chart"])
    summary = {
        label: {
            "n_trials": len(trials),
            "subtask_counts": subtask_counts(trials),
            "failure_modes": failure_mode_counts(trials),
        }
        for label, trials in rows.items()
    }
    paths["json"].write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return paths


def write_metrics_table(
    metrics: Mapping[str, Mapping[str, float]], output_dir: str | os.PathLike
) -> dict[str, Path]:
    """Markdown table of every scalar metric, one row per run (any runner, offline too)."""
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    columns = sorted({key for values in metrics.values() for key in values})
    lines = ["| Run | " + " | ".join(columns) + " |", "|" + "---|" * (len(columns) + 1)]
    for label, values in metrics.items():
        cells = [f"{values[c]:.4g}" if c in values else "" for c in columns]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    path = output_dir / "metrics_table.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return {"metrics_table": path}
