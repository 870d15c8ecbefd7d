"""Simulated environments in worker processes, stepped a whole action chunk per call.

The policy stays in the parent process, where observations of all running trials are batched
into one ``predict_action`` call; the workers only do physics and rendering, so two cores
give two environments stepping while the parent runs inference.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class ChunkResult:
    """What one environment reports after executing an action chunk."""

    observations: list[dict[str, np.ndarray]]
    infos: list[dict[str, Any]]
    done: bool
    frames: list[np.ndarray] = field(default_factory=list)


def _execute_chunk(env, actions: np.ndarray, record: bool, video_keys) -> ChunkResult:
    observations, infos, frames = [], [], []
    done = False
    for action in actions:
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        infos.append(info)
        if record:
            frames.append(np.concatenate([obs[k] for k in video_keys], axis=1))
        if terminated or truncated:
            done = True
            break
    return ChunkResult(observations, infos, done, frames)


def _worker(conn, make_env: Callable[[], Any], video_keys) -> None:
    env = None
    try:
        env = make_env()
        while True:
            command, payload = conn.recv()
            if command == "reset":
                obs = env.reset(seed=payload)
                conn.send(("ok", obs))
            elif command == "chunk":
                actions, record = payload
                conn.send(("ok", _execute_chunk(env, actions, record, video_keys)))
            elif command == "close":
                break
    except (EOFError, KeyboardInterrupt):
        pass
    except Exception:  # noqa: BLE001 - the parent re-raises it with the worker's traceback
        conn.send(("error", traceback.format_exc()))
    finally:
        if env is not None:
            env.close()
        conn.close()


class EnvWorkerPool:
    """``n_workers`` processes, each owning one environment built by ``make_env``.

    ``make_env`` must be picklable (a module-level function or ``functools.partial``).
    """

    def __init__(self, make_env: Callable[[], Any], n_workers: int, video_keys=()):
        ctx = mp.get_context("spawn")
        self._conns = []
        self._procs = []
        for _ in range(n_workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, make_env, tuple(video_keys)))
            proc.daemon = True
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)

    def __len__(self) -> int:
        return len(self._conns)

    def _receive(self, i: int):
        status, payload = self._conns[i].recv()
        if status == "error":
            raise RuntimeError(f"environment worker {i} failed:\n{payload}")
        return payload

    def _broadcast(self, command: str, payloads: dict[int, Any]) -> dict[int, Any]:
        """Send to every named worker first, then collect, so the workers run in parallel."""
        for i, payload in payloads.items():
            self._conns[i].send((command, payload))
        return {i: self._receive(i) for i in payloads}

    def reset(self, seeds: dict[int, int]) -> dict[int, dict[str, np.ndarray]]:
        """Reset worker ``i`` with ``seeds[i]``; returns each first observation."""
        return self._broadcast("reset", seeds)

    def execute(
        self, chunks: dict[int, np.ndarray], record: dict[int, bool]
    ) -> dict[int, ChunkResult]:
        """Execute ``chunks[i]`` in worker ``i``, recording video frames where asked."""
        return self._broadcast("chunk", {i: (a, record.get(i, False)) for i, a in chunks.items()})

    def close(self) -> None:
        for conn in self._conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
