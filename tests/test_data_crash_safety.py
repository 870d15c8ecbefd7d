"""A writer killed (SIGKILL) in the middle of add_episode loses only that episode."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import zarr

from diffpour.common.replay_buffer import ReplayBuffer

KEYS = [f"k{i}" for i in range(10)]
BIG_STEPS = 500_000

# The writer appends one large episode (10 arrays of 16 MB); the test kills it as soon as
# the first array has grown, i.e. while the other nine are still unwritten.
WRITER = """
import sys
import numpy as np
from diffpour.common.replay_buffer import ReplayBuffer
rb = ReplayBuffer.open(sys.argv[1], mode="a")
rng = np.random.default_rng(7)
episode = {k: rng.standard_normal((int(sys.argv[2]), 8), dtype=np.float32)
           for k in sys.argv[3].split(",")}
open(sys.argv[4], "w").close()  # data generated, about to write
rb.add_episode(episode)
"""


def _rows_in_metadata(path, key):
    meta = path / "data" / key / ".zarray"
    try:
        return json.loads(meta.read_text())["shape"][0]
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _small_episode(seed, length):
    rng = np.random.default_rng(seed)
    return {k: rng.standard_normal((length, 8), dtype=np.float32) for k in KEYS}


def test_sigkill_mid_add_episode_then_reopen_and_append(tmp_path):
    path = tmp_path / "crash.zarr"
    rb = ReplayBuffer.create(path)
    first = _small_episode(0, 30)
    rb.add_episode(first)

    ready = tmp_path / "ready"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path), str(BIG_STEPS), ",".join(KEYS), str(ready)]
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            rows = _rows_in_metadata(path, KEYS[0])
            if ready.exists() and rows is not None and rows > 30:
                os.kill(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.002)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, "writer was not killed mid-write"

    # The kill landed inside add_episode: the first array grew, the last one did not.
    assert _rows_in_metadata(path, KEYS[0]) == 30 + BIG_STEPS
    assert _rows_in_metadata(path, KEYS[-1]) == 30

    reopened = ReplayBuffer.open(path, mode="r")
    assert reopened.n_episodes == 1 and reopened.n_steps == 30
    assert reopened[KEYS[0]].shape == (30, 8)  # leftover rows are invisible
    for k in KEYS:
        np.testing.assert_array_equal(reopened[k][:], first[k])

    appender = ReplayBuffer.open(path, mode="a")
    second = _small_episode(1, 12)
    appender.add_episode(second)
    final = ReplayBuffer.open(path, mode="r")
    np.testing.assert_array_equal(final.episode_ends, [30, 42])
    for k in KEYS:
        assert final[k].array.shape[0] == 42  # leftovers trimmed by the append
        np.testing.assert_array_equal(final.get_episode(1)[k], second[k])
        np.testing.assert_array_equal(final.get_episode(0)[k], first[k])


def test_torn_commit_leaves_previous_episodes(tmp_path):
    """A kill between growing meta/episode_ends and writing the new end leaves a fill
    value there; it must read as uncommitted and be overwritten by the next append."""
    path = tmp_path / "torn.zarr"
    rb = ReplayBuffer.create(path)
    rb.add_episode(_small_episode(0, 5))
    rb.add_episode(_small_episode(1, 6))
    ends = zarr.open_group(str(path), mode="r+")["meta/episode_ends"]
    ends.resize((3,))  # what add_episode does right before it writes the end

    torn = ReplayBuffer.open(path, mode="a")
    assert torn.n_episodes == 2 and torn.n_steps == 11
    torn.add_episode(_small_episode(2, 4))
    np.testing.assert_array_equal(ReplayBuffer.open(path).episode_ends, [5, 11, 15])
