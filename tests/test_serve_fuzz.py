"""10,000 mutated and random frames against one server on 127.0.0.1, beside a good client.

Every fuzzed frame must be met with an error reply or the end of its connection, none may
go unanswered (a hang), no connection thread may die of an exception, the server must stay
up with its memory bounded, and the well-behaved client must get the very actions it got
before the fuzz.
"""

import gc
import logging
import re
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from serve_helpers import episode, step_obs, tiny_served_policy, wait_for

from diffpour.real_world.serving.config import ServerConfig
from diffpour.real_world.serving.fault_clients import FUZZ_KINDS, FuzzReport, fuzz_server
from diffpour.real_world.serving.server import PolicyServer

FUZZ_FRAMES = 10_000
FUZZ_THREADS = 2
# Resident memory of this process (server and clients; Linux /proc) the fuzz may add, and
# its peak above the start. Frames announcing up to 32 MiB that never come must not make the
# server hold that much (it allocates as bytes arrive; allocating the announced size at once
# took the peak 190 MiB up in a trial). The allocator's arenas for the connection threads
# grow for the first few thousand frames, then stay (about 36 MiB in all in a trial).
MAX_GROWTH_KIB = 32 << 10
MAX_PEAK_KIB = 48 << 10
# Objects the garbage collector tracks (dicts, lists, messages...) the fuzz may leave: a
# leak of one per frame would be 10,000.
MAX_NEW_OBJECTS = 1_000
STATUS = Path("/proc/self/status")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    return tiny_served_policy(tmp_path_factory.mktemp("fuzz"))


def memory_kib() -> tuple[int, int]:
    """(resident, peak resident since :func:`reset_peak`) of this process, in KiB."""
    status = STATUS.read_text()
    return tuple(int(re.search(rf"{key}:\s+(\d+) kB", status).group(1))
                 for key in ("VmRSS", "VmHWM"))


def reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")


def connection_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("policy-server-conn-")]


def wait_until_idle(server: PolicyServer) -> None:
    """Until the server has no connection and every connection thread has ended."""
    wait_for(lambda: not server.connections.open_connections and not connection_threads(),
             timeout_s=60.0)


def fuzz_beside_a_good_client(address, obs, rb, frames: int, seeds) -> tuple[FuzzReport, list]:
    """``frames`` fuzzed frames from one thread per seed while a good client runs episodes
    from step 0 back to back; (the merged report, the good client's episodes)."""
    stop = threading.Event()
    episodes = []

    def good_client() -> None:
        while not stop.is_set():
            episodes.append(episode(address, rb, 0))

    good = threading.Thread(target=good_client)
    good.start()
    try:
        with ThreadPoolExecutor(len(seeds)) as pool:
            runs = [pool.submit(fuzz_server, address, obs, frames // len(seeds),
                                np.random.default_rng(seed)) for seed in seeds]
            reports = [run.result(timeout=300) for run in runs]
    finally:
        stop.set()
        good.join(120)
    return FuzzReport.merged(reports), episodes


@pytest.mark.slow
@pytest.mark.skipif(not STATUS.exists(), reason="reads memory from Linux /proc")
def test_fuzzed_frames_are_refused_and_the_good_client_is_served_the_same(
    served, caplog, monkeypatch, one_torch_thread
):
    policy, shape_meta, rb = served
    obs = step_obs(rb, 3)
    caplog.set_level(logging.ERROR, logger="diffpour.real_world.serving")  # 10,000 warnings
    crashed = []
    monkeypatch.setattr(threading, "excepthook", crashed.append)
    config = ServerConfig(port=0, seed=7, max_connections=32)
    with PolicyServer(policy, shape_meta, config) as server:
        address = server.address
        before = episode(address, rb, 0)
        # The same at a tenth of the scale first: what the allocator and the session store
        # (max_sessions) take once is not counted as growth.
        fuzz_beside_a_good_client(address, obs, rb, FUZZ_FRAMES // 10, (100, 101))
        wait_until_idle(server)
        gc.collect()
        reset_peak()
        start_kib, start_objects = memory_kib()[0], len(gc.get_objects())

        report, during = fuzz_beside_a_good_client(
            address, obs, rb, FUZZ_FRAMES, range(FUZZ_THREADS))
        wait_until_idle(server)
        gc.collect()
        end_kib, peak_kib = memory_kib()
        new_objects = len(gc.get_objects()) - start_objects - len(during)

        # Up, serving, and nothing left behind.
        assert server.connections.accepting and not server.stopped
        after = episode(address, rb, 0)
        wait_until_idle(server)
        assert len(server.sessions) <= server.sessions.max_sessions

    print(f"\nfuzz: {sum(report.sent.values())} frames on {report.connections} connections; "
          f"per kind {dict(sorted(report.sent.items()))}; error codes "
          f"{dict(sorted(report.codes.items()))}; resident memory "
          f"{start_kib / 1024:.0f} MiB before, {(end_kib - start_kib) / 1024:+.1f} MiB after, "
          f"peak {(peak_kib - start_kib) / 1024:+.1f} MiB; {new_objects:+d} objects")
    assert sum(report.sent.values()) >= FUZZ_FRAMES
    assert set(report.sent) == set(FUZZ_KINDS)  # every kind was sent
    # Every frame got an error reply (only the expected codes: no problem reported), but
    # those whose sender reset the connection right after them, which cannot be answered.
    for kind in set(FUZZ_KINDS) - {"reset_mid_frame"}:
        assert report.answered[kind] == report.sent[kind], kind
    assert report.closed["reset_mid_frame"] == report.sent["reset_mid_frame"]
    assert report.problems == []
    assert report.hangs == []
    assert crashed == []
    assert {"bad_header", "bad_array", "bad_observation", "bad_request", "unknown_type",
            "bad_magic", "unsupported_version", "frame_too_large", "truncated_frame"} <= set(
        report.codes)

    assert during, "the good client was not served during the fuzz"
    for actions in [*during, after]:
        np.testing.assert_array_equal(np.stack(actions), np.stack(before))

    assert end_kib - start_kib < MAX_GROWTH_KIB
    assert peak_kib - start_kib < MAX_PEAK_KIB
    assert new_objects < MAX_NEW_OBJECTS
