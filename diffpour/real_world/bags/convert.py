"""Convert ROS 2 bags into a kuka_pouring zarr replay buffer, one bag per episode (the
command line: :mod:`diffpour.real_world.convert_bags`).

Appending is safe: bags already in the dataset (by content fingerprint, kept in the
store's attributes) are not added again, and a bag that cannot be read or aligned is
reported and skipped without touching what the dataset already holds.
"""

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from diffpour.common.replay_buffer import ReplayBuffer
from diffpour.real_world.bags.conversion_spec import ConversionSpec
from diffpour.real_world.bags.episode import Episode, read_episode
from diffpour.real_world.bags.reader import BagConfigError, bag_fingerprint, find_bags

log = logging.getLogger(__name__)

CONVERTED_KEY = "converted_bags"  # store attribute: one record per converted bag
PENDING_KEY = "converting_bag"  # store attribute: the bag being written, until it commits
CONFIG_KEY = "bag_conversion"  # store attribute: the settings of the first conversion


@dataclass
class ConversionSummary:
    """What a conversion run did with each bag."""

    output: Path
    converted: list[dict] = field(default_factory=list)
    already_converted: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (bag, reason)

    def report(self) -> str:
        steps = sum(record["n_steps"] for record in self.converted)
        lines = [
            f"convert_bags → {self.output}: {len(self.converted)} converted ({steps} steps), "
            f"{len(self.already_converted)} already in the dataset, {len(self.skipped)} skipped"
        ]
        lines += [f"  converted {r['name']} ({r['n_steps']} steps)" for r in self.converted]
        lines += [f"  already converted {name}" for name in self.already_converted]
        lines += [f"  SKIPPED {name}: {reason}" for name, reason in self.skipped]
        return "\n".join(lines)


def convert_bags(
    inputs: str | Path | Iterable[str | Path],
    output: str | Path,
    spec: ConversionSpec,
    progress: bool = True,
) -> ConversionSummary:
    """Append every new bag under ``inputs`` as an episode of the dataset at ``output``."""
    bags = find_bags(inputs)
    output = Path(output)
    buffer = _open_existing(output)  # a new dataset is created with its first episode
    done_ids = set()
    if buffer is not None:
        _check_same_rate(buffer, output, spec)
        _settle_pending(buffer)
        done_ids = {record["id"] for record in buffer.attrs.get(CONVERTED_KEY, [])}
    summary = ConversionSummary(output=output)
    # disable=None: no bar where stderr is not a terminal (logs, pipes)
    bar = tqdm(bags, desc="convert bags", unit="bag", disable=None if progress else True)
    for bag in bar:
        bar.set_postfix_str(bag.name)
        try:
            bag_id = bag_fingerprint(bag)
        except OSError as err:
            summary.skipped.append((str(bag), f"unreadable: {err}"))
            continue
        if bag_id in done_ids:
            summary.already_converted.append(str(bag))
            continue
        try:
            episode = read_episode(bag, spec)
        except BagConfigError:
            raise
        except Exception as err:  # a corrupt, truncated or badly aligned bag: report, go on
            summary.skipped.append((str(bag), f"{type(err).__name__}: {err}"))
            log.warning("skipping bag %s: %s", bag, err)
            continue
        if buffer is None:
            buffer = ReplayBuffer.create(output)
        _check_compatible(buffer, output, bag, episode)
        record = _append(buffer, bag, bag_id, episode, spec)
        done_ids.add(bag_id)
        summary.converted.append(record)
    return summary


def _open_existing(output: Path) -> ReplayBuffer | None:
    holds_store = output.is_dir() and any(
        (output / marker).exists() for marker in ("zarr.json", ".zgroup")
    )
    return ReplayBuffer.open(output, mode="a") if holds_store else None


def _check_same_rate(buffer: ReplayBuffer, output: Path, spec: ConversionSpec) -> None:
    """Episodes of one dataset share one clock: refuse to append at another rate."""
    earlier = buffer.attrs.get(CONFIG_KEY) or {}
    if buffer.n_episodes and "rate_hz" in earlier and earlier["rate_hz"] != spec.rate_hz:
        raise BagConfigError(
            f"dataset {output}: its episodes were converted at rate_hz={earlier['rate_hz']}, "
            f"this run uses rate_hz={spec.rate_hz}; use the same rate or another dataset"
        )


def _settle_pending(buffer: ReplayBuffer) -> None:
    """Finish the bookkeeping of a run that stopped between writing an episode and its record.

    ``meta/episode_ends`` is the commit point: if the pending episode made it in, record the
    bag as converted; otherwise the episode never existed and the bag will be converted again.
    """
    pending = buffer.attrs.get(PENDING_KEY)
    if not pending:
        return
    if buffer.n_episodes > pending["episode"]:
        buffer.attrs[CONVERTED_KEY] = [*buffer.attrs.get(CONVERTED_KEY, []), pending]
    buffer.attrs[PENDING_KEY] = None


def _check_compatible(buffer: ReplayBuffer, output: Path, bag: Path, episode: Episode) -> None:
    """Refuse to mix episodes with different fields or shapes into one dataset."""
    if buffer.n_episodes == 0:
        return
    have, new = set(buffer.keys()), set(episode.data)
    if have != new:
        raise BagConfigError(
            f"dataset {output}: episodes hold {sorted(have)}, but bag {bag} converts to "
            f"{sorted(new)}; convert it with the same topics or into another dataset"
        )
    for key, values in episode.data.items():
        expected = tuple(buffer[key].shape[1:])
        if tuple(values.shape[1:]) != expected:
            raise BagConfigError(
                f"dataset {output}: {key} has per-step shape {expected}, but bag {bag} "
                f"converts to {tuple(values.shape[1:])} (check image_size)"
            )


def _append(
    buffer: ReplayBuffer, bag: Path, bag_id: str, episode: Episode, spec: ConversionSpec
) -> dict:
    record = {
        "id": bag_id,
        "name": bag.name,
        "episode": int(buffer.n_episodes),
        "n_steps": int(episode.n_steps),
        "start_time_ns": int(episode.start_time_ns),
        "action_source": episode.action_source,
    }
    if CONFIG_KEY not in buffer.attrs:
        buffer.attrs[CONFIG_KEY] = spec.summary()
    buffer.attrs[PENDING_KEY] = record
    buffer.add_episode({key: np.ascontiguousarray(v) for key, v in episode.data.items()})
    buffer.attrs[CONVERTED_KEY] = [*buffer.attrs.get(CONVERTED_KEY, []), record]
    buffer.attrs[PENDING_KEY] = None
    return record
