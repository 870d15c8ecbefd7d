"""Fixed-length windows over the episodes of a replay buffer, with edge padding.

A window of ``sequence_length`` steps may start up to ``pad_before`` steps before an
episode and end up to ``pad_after`` steps after it; steps outside the episode repeat its
first / last frame (as in diffusion_policy). Windows never cross episode boundaries.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from diffpour.common.codecs import is_image_array

# Arrays up to this size are decoded into RAM once: low-dim streams are tiny, and a numpy
# slice is ~100x cheaper than a zarr read.
_CACHE_MAX_BYTES = 1 << 30


def get_val_mask(n_episodes: int, val_ratio: float, seed: int = 0) -> np.ndarray:
    """Boolean (n_episodes,) mask of validation episodes; at least one episode stays for
    training, and at least one goes to validation when ``val_ratio > 0`` and n >= 2."""
    if not 0.0 <= val_ratio < 1.0:
        raise ValueError(f"val_ratio must be in [0, 1), found {val_ratio}")
    mask = np.zeros(n_episodes, dtype=bool)
    if val_ratio <= 0 or n_episodes < 2:
        return mask
    n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
    rng = np.random.default_rng(seed)
    mask[rng.choice(n_episodes, size=n_val, replace=False)] = True
    return mask


def downsample_mask(mask: np.ndarray, max_n: int | None, seed: int = 0) -> np.ndarray:
    """Keep at most ``max_n`` of the True entries of ``mask``, chosen at random."""
    mask = np.asarray(mask, dtype=bool)
    if max_n is None or mask.sum() <= max_n:
        return mask.copy()
    if max_n < 0:
        raise ValueError(f"max_n must be >= 0, found {max_n}")
    chosen = np.random.default_rng(seed).choice(np.flatnonzero(mask), size=max_n, replace=False)
    out = np.zeros_like(mask)
    out[chosen] = True
    return out


class SequenceSampler:
    """Index of every padded window of the selected episodes.

    ``key_first_k`` maps a key to the number of leading window steps to load for it (image
    keys only need the n_obs_steps observation frames); those keys come back with that
    many steps instead of ``sequence_length``. ``arrays`` supplies ready (T, ...) arrays
    for some keys (e.g. a transformed torque) instead of reading the buffer's.
    """

    def __init__(
        self,
        replay_buffer,
        sequence_length: int,
        pad_before: int = 0,
        pad_after: int = 0,
        keys: Iterable[str] | None = None,
        key_first_k: Mapping[str, int] | None = None,
        episode_mask: np.ndarray | None = None,
        cache_low_dim: bool = True,
        arrays: Mapping[str, np.ndarray] | None = None,
    ):
        if sequence_length < 1:
            raise ValueError(f"sequence_length must be >= 1, found {sequence_length}")
        if pad_before < 0 or pad_after < 0:
            raise ValueError(f"padding must be >= 0, found {pad_before=} {pad_after=}")
        self.replay_buffer = replay_buffer
        self.sequence_length = int(sequence_length)
        self.pad_before = int(pad_before)
        self.pad_after = int(pad_after)
        self.keys = list(replay_buffer.keys()) if keys is None else list(keys)
        # A key may come only as an array computed from the store (a derived observation).
        missing = [k for k in self.keys if k not in replay_buffer and k not in (arrays or {})]
        if missing:
            raise KeyError(f"sampler keys {missing} not in replay buffer {replay_buffer.keys()}")
        self.key_first_k = {k: min(int(v), sequence_length) for k, v in (key_first_k or {}).items()}

        n_episodes = replay_buffer.n_episodes
        if episode_mask is None:
            episode_mask = np.ones(n_episodes, dtype=bool)
        episode_mask = np.asarray(episode_mask, dtype=bool)
        if episode_mask.shape != (n_episodes,):
            raise ValueError(
                f"episode_mask shape expected ({n_episodes},), found {episode_mask.shape}"
            )
        self.episode_mask = episode_mask
        self.indices = self._build_indices(np.asarray(replay_buffer.episode_ends), episode_mask)

        self._arrays = {}
        given = arrays or {}
        for key in self.keys:
            if key in given:
                if len(given[key]) != replay_buffer.n_steps:
                    raise ValueError(
                        f"arrays[{key!r}] has {len(given[key])} steps, the replay buffer "
                        f"{replay_buffer.n_steps}"
                    )
                self._arrays[key] = given[key]
                continue
            arr = replay_buffer[key]
            small = arr.nbytes <= _CACHE_MAX_BYTES and not is_image_array(arr.shape, arr.dtype)
            self._arrays[key] = np.asarray(arr[:]) if cache_low_dim and small else arr

    def _build_indices(self, episode_ends: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """(N, 3) int64 rows: episode start, episode end, window start relative to episode."""
        starts = np.concatenate([[0], episode_ends[:-1]]).astype(np.int64)
        rows = []
        for ep in np.flatnonzero(mask):
            start, end = int(starts[ep]), int(episode_ends[ep])
            length = end - start
            first = -self.pad_before
            last = length - self.sequence_length + self.pad_after
            if last < first:
                continue  # episode too short for even one padded window
            offsets = np.arange(first, last + 1, dtype=np.int64)
            rows.append(
                np.stack([np.full_like(offsets, start), np.full_like(offsets, end), offsets], 1)
            )
        if not rows:
            return np.zeros((0, 3), dtype=np.int64)
        return np.concatenate(rows)

    def __len__(self) -> int:
        return len(self.indices)

    def window_steps(self, idx: int | np.ndarray, n: int | None = None) -> np.ndarray:
        """Buffer indices of the first ``n`` window steps of sample ``idx`` (edge-padded):
        (n,) for one sample, (len(idx), n) for an array of samples."""
        rows = self.indices[idx]
        ep_start, ep_end, offset = rows[..., 0:1], rows[..., 1:2], rows[..., 2:3]
        n = self.sequence_length if n is None else n
        rel = np.clip(offset + np.arange(n), 0, ep_end - ep_start - 1)
        return rel + ep_start

    def _window(self, key: str, idx: int) -> np.ndarray:
        steps = self.window_steps(idx, self.key_first_k.get(key, self.sequence_length))
        lo, hi = int(steps[0]), int(steps[-1]) + 1
        block = self._arrays[key][lo:hi]  # one contiguous read, then repeat edges
        return block[steps - lo]

    def sample_sequence(self, idx: int) -> dict[str, np.ndarray]:
        return {key: self._window(key, idx) for key in self.keys}

    def sample_sequences(self, idx: Iterable[int]) -> dict[str, np.ndarray]:
        """The windows of samples ``idx`` stacked, (len(idx), steps, ...) per key: one gather
        per key from the arrays held in RAM (a per-sample slice costs ~70 us of Python, a
        training batch's worth more than the small policy's step), window by window from
        the others (a zarr array)."""
        idx = np.asarray(list(idx), dtype=np.int64)
        out = {}
        for key in self.keys:
            values = self._arrays[key]
            if isinstance(values, np.ndarray):
                n = self.key_first_k.get(key, self.sequence_length)
                out[key] = values[self.window_steps(idx, n)]
            else:
                out[key] = np.stack([self._window(key, int(i)) for i in idx])
        return out
