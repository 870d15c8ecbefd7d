"""Subtask tables in the layout of the thesis's Table 5.2, and failure-mode counts.

A trial is a dict with one boolean per subtask (``right_grasp``, ``left_grasp``,
``start_pouring``, ``success``) and a ``failure_mode`` string (``"none"`` on success).
"""

from collections import Counter
from collections.abc import Iterable, Mapping, Sequence

SUBTASKS = ("right_grasp", "left_grasp", "start_pouring", "success")
SUBTASK_TITLES = {
    "right_grasp": "Right Grasp (Empty)",
    "left_grasp": "Left Grasp (Filled)",
    "start_pouring": "Start Pouring",
    "success": "Success",
}


def subtask_counts(trials: Iterable[Mapping]) -> dict[str, int]:
    """Number of trials that reached each subtask."""
    trials = list(trials)
    return {name: sum(bool(t[name]) for t in trials) for name in SUBTASKS}


def failure_mode_counts(trials: Iterable[Mapping]) -> dict[str, int]:
    """How often each failure mode ended a trial (successful trials count as ``none``)."""
    return dict(sorted(Counter(t.get("failure_mode", "none") for t in trials).items()))


def format_subtask_table(rows: Mapping[str, Sequence[Mapping]], label: str = "Policy") -> str:
    """Markdown table: one row per policy, the counts per subtask over its trials."""
    header = [label, *(SUBTASK_TITLES[s] for s in SUBTASKS), "Trials"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, trials in rows.items():
        counts = subtask_counts(trials)
        cells = [name, *(str(counts[s]) for s in SUBTASKS), str(len(trials))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def format_failure_table(rows: Mapping[str, Sequence[Mapping]], label: str = "Policy") -> str:
    """Markdown table of failure-mode counts, one row per policy."""
    per_row = {name: failure_mode_counts(trials) for name, trials in rows.items()}
    modes = sorted({mode for counts in per_row.values() for mode in counts})
    lines = ["| " + " | ".join([label, *modes]) + " |", "|" + "---|" * (len(modes) + 1)]
    for name, counts in per_row.items():
        lines.append("| " + " | ".join([name, *(str(counts.get(m, 0)) for m in modes)]) + " |")
    return "\n".join(lines) + "\n"
