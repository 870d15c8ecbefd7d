"""What a replay buffer holds: keys, dtypes, shapes, codecs, episodes, rate, value ranges.

    python -m diffpour.dataset.info PATH [--json] [--frames N]

Works on any store in the diffusion_policy layout (``data/<key>`` arrays, ``meta/episode_ends``),
zarr format 2 or 3, a directory or a ``.zarr.zip``: the simulator's collections, converted
bags and diffusion_policy's datasets. Low-dimensional arrays are read in full for their
ranges; camera arrays only at ``--frames`` evenly spaced steps (decoding every frame of a
large store takes minutes).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from diffpour.common.codecs import is_image_array
from diffpour.common.replay_buffer import ReplayBuffer

DEFAULT_FRAMES = 8
_SHOWN_ITEMS = 6  # longer lists are summarised


def dataset_info(path: str | os.PathLike, frames: int = DEFAULT_FRAMES) -> dict[str, Any]:
    """The summary of the store at ``path`` as JSON-ready values."""
    path = Path(path)
    buffer = ReplayBuffer.open(path)
    lengths = buffer.episode_lengths
    return {
        "path": str(path),
        "zarr_format": buffer.root.metadata.zarr_format,
        "size_on_disk": _size_on_disk(path),
        "episodes": buffer.n_episodes,
        "steps": buffer.n_steps,
        "episode_lengths": [int(n) for n in lengths],
        "rate": recording_rate(buffer),
        "keys": {key: _key_info(buffer, key, frames) for key in buffer.keys()},
        "attributes": {str(k): _summary(v) for k, v in sorted(buffer.attrs.items())},
    }


def _size_on_disk(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(
        (Path(folder) / name).stat().st_size
        for folder, _, names in os.walk(path)
        for name in names
    )


def recording_rate(buffer: ReplayBuffer) -> dict[str, Any] | None:
    """The clock of the episodes: from data/timestamp, else from a recorded rate attribute."""
    if "timestamp" in buffer and buffer.n_steps > 1:
        stamps = np.asarray(buffer["timestamp"][:], dtype=np.float64)
        steps, durations = [], []
        for episode in range(buffer.n_episodes):
            t = stamps[buffer.episode_slice(episode)]
            if len(t) > 1:
                steps.append(np.diff(t))
                durations.append(float(t[-1] - t[0]))
        if steps:
            step = float(np.median(np.concatenate(steps)))
            return {
                "hz": 1.0 / step if step > 0 else None,
                "step_s": step,
                "source": "median step of data/timestamp",
                "duration_s": [min(durations), float(np.mean(durations)), max(durations)],
            }
    for key, source in (("fps", "attribute fps"), ("rate_hz", "attribute rate_hz")):
        if key in buffer.attrs:
            return {"hz": float(buffer.attrs[key]), "source": source}
    conversion = buffer.attrs.get("bag_conversion") or {}
    if "rate_hz" in conversion:
        return {"hz": float(conversion["rate_hz"]), "source": "attribute bag_conversion.rate_hz"}
    return None


def _codec_names(array) -> list[str]:
    codecs = [*array.filters, *array.compressors]
    return [getattr(c, "codec_id", None) or type(c).__name__ for c in codecs]


def _key_info(buffer: ReplayBuffer, key: str, frames: int) -> dict[str, Any]:
    view = buffer[key]
    image = is_image_array(view.shape, view.dtype)
    info = {
        "dtype": str(view.dtype),
        "shape": list(view.shape),
        "chunks": list(view.chunks),
        "codecs": _codec_names(view.array),
        "stored_bytes": view.nbytes_stored,
        "raw_bytes": view.nbytes,
        "uncommitted_rows": int(view.array.shape[0] - view.n_steps),
    }
    if view.n_steps == 0 or not (
        np.issubdtype(view.dtype, np.number) or np.issubdtype(view.dtype, np.bool_)
    ):
        return info
    if image:
        steps = np.unique(np.linspace(0, view.n_steps - 1, max(1, frames)).astype(np.int64))
        values = np.stack([view[int(step)] for step in steps])
        info["range_over"] = f"{len(steps)} frames"
    else:
        values = np.asarray(view[:])
        info["range_over"] = "all steps"
    numbers = values.astype(np.float64)
    finite = np.isfinite(numbers)
    info["non_finite"] = int(numbers.size - finite.sum())
    info["range"] = (
        [_number(numbers[finite].min()), _number(numbers[finite].max())] if finite.any() else None
    )
    return info


def _number(value: float) -> int | float:
    return int(value) if float(value).is_integer() else float(value)


def _summary(value: Any) -> Any:
    """An attribute as is when short; long lists shortened to a count and their first items,
    lists of records (one per episode or bag) to a count."""
    if isinstance(value, Mapping):
        return {str(k): _summary(v) for k, v in value.items()}
    records = isinstance(value, list) and any(isinstance(v, Mapping | list) for v in value)
    if records:  # e.g. one record per episode
        return {"list_of": len(value)}
    if isinstance(value, list) and len(value) > _SHOWN_ITEMS:
        return {"list_of": len(value), "first": value[:3]}
    if isinstance(value, list):
        return [_summary(v) for v in value]
    return value


# ---------------------------------------------------------------------------- text output
def format_info(info: Mapping[str, Any]) -> str:
    """The summary as the command prints it."""
    lines = [
        f"{info['path']}: zarr format {info['zarr_format']}, "
        f"{_bytes(info['size_on_disk'])} on disk"
    ]
    lengths = info["episode_lengths"]
    lines.append(f"episodes: {info['episodes']} ({info['steps']} steps)")
    if lengths:
        shown = ", ".join(str(n) for n in lengths[:10]) + (", ..." if len(lengths) > 10 else "")
        lines.append(
            f"lengths: min {min(lengths)} / mean {np.mean(lengths):.1f} / max {max(lengths)} "
            f"steps ({shown})"
        )
    lines.append(f"rate: {_format_rate(info['rate'])}")
    lines.append("")
    rows = [("key", "dtype", "shape", "codecs", "stored", "ratio", "range")]
    for key, item in info["keys"].items():
        ratio = item["raw_bytes"] / item["stored_bytes"] if item["stored_bytes"] else 0.0
        rows.append((
            key,
            item["dtype"],
            str(tuple(item["shape"])),
            "+".join(item["codecs"]) or "none",
            _bytes(item["stored_bytes"]),
            f"{ratio:.1f}x",
            _format_range(item),
        ))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    for row in rows:  # columns padded to their widest cell; the range closes the line
        cells = [cell.ljust(width) for cell, width in zip(row[:-1], widths, strict=True)]
        lines.append("  ".join([*cells, row[-1]]).rstrip())
    torn = {k: v["uncommitted_rows"] for k, v in info["keys"].items() if v["uncommitted_rows"]}
    if torn:
        lines.append(f"rows past the last committed episode (an interrupted write): {torn}")
    if info["attributes"]:
        lines += ["", "attributes:"]
        lines += _format_attributes(info["attributes"], indent=2)
    return "\n".join(lines)


def _bytes(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def _format_rate(rate: Mapping[str, Any] | None) -> str:
    if rate is None or rate.get("hz") is None:
        return "unknown (no data/timestamp, no rate attribute)"
    text = f"{rate['hz']:.3g} Hz ({rate['source']})"
    if "duration_s" in rate:
        low, mean, high = rate["duration_s"]
        text += f"; episodes last {low:.1f}-{high:.1f} s (mean {mean:.1f} s)"
    return text


def _format_range(item: Mapping[str, Any]) -> str:
    if "range" not in item:
        return ""
    if item["range"] is None:
        return "no finite values"
    low, high = (f"{v:.4g}" if abs(v) < 1e5 else f"{v:.1f}" for v in item["range"])
    text = f"[{low}, {high}]"  # large values (times in s) in full
    if item["range_over"] != "all steps":
        text += f" over {item['range_over']}"
    if item["non_finite"]:
        text += f", {item['non_finite']} NaN/Inf"
    return text


def _format_attributes(attributes: Mapping[str, Any], indent: int) -> list[str]:
    lines = []
    pad = " " * indent
    for key, value in attributes.items():
        if isinstance(value, Mapping) and "list_of" in value:
            first = value.get("first")
            tail = f" ({', '.join(map(str, first))}, ...)" if first else ""
            lines.append(f"{pad}{key}: list of {value['list_of']}{tail}")
        elif isinstance(value, Mapping) and value:
            lines.append(f"{pad}{key}:")
            lines += _format_attributes(value, indent + 2)
        else:
            lines.append(f"{pad}{key}: {json.dumps(value)}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m diffpour.dataset.info",
        description="Summarise a zarr replay buffer (diffpour or diffusion_policy layout).",
    )
    parser.add_argument("path", help="the store: a .zarr directory or a .zarr.zip")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument(
        "--frames", type=int, default=DEFAULT_FRAMES,
        help=f"camera frames read for their value range (default {DEFAULT_FRAMES})",
    )
    args = parser.parse_args(argv)
    try:
        info = dataset_info(args.path, frames=args.frames)
    except (FileNotFoundError, ValueError) as err:  # not a store, not a replay buffer, codec
        print(f"info: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(info, indent=2) if args.json else format_info(info))
    return 0


if __name__ == "__main__":
    sys.exit(main())
