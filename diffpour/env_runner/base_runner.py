"""Env runners evaluate a policy during training (every ``rollout_every``) and in eval.py."""

from __future__ import annotations

import os
from pathlib import Path


class BaseRunner:
    """``run(policy)`` returns flat metrics such as ``{"test/mean_score": 0.4}``.

    Files a runner writes (videos, per-trial logs) go under ``output_dir``.
    """

    def __init__(self, output_dir: str | os.PathLike):
        self.output_dir = Path(output_dir)

    def run(self, policy) -> dict[str, float]:
        raise NotImplementedError


class NullRunner(BaseRunner):
    """For tasks without an environment (real-robot data): no rollouts, no metrics."""

    def run(self, policy) -> dict[str, float]:
        return {}
