"""Starting train.py under torchrun or a sweep launcher on 127.0.0.1; comparing trainings."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import torch
from helpers import REPO, TRAIN_CONFIG, compose_config

from diffpour.common.checkpoint import load_checkpoint
from diffpour.workspace.train_diffusion_unet_hybrid_workspace import (
    LOG_FILE,
    TrainDiffusionUnetHybridWorkspace,
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_env(**extra: str) -> dict[str, str]:
    """One thread per process (tiny models, a shared machine); the group on loopback only."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo",
           "MASTER_ADDR": "127.0.0.1", **extra}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE"):
        env.pop(key, None)
    return env


def torchrun(nproc: int, *train_args: str, script: Path = REPO / "train.py") -> list[str]:
    """The command line of ``torchrun --nproc_per_node=nproc train.py train_args`` (or of
    another training ``script``)."""
    return [
        sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}",
        "--nnodes=1", "--master_addr=127.0.0.1", f"--master_port={free_port()}",
        str(script), *train_args,
    ]


def tiny_overrides(dataset_path) -> list[str]:
    return [
        "task=kuka_pouring", "+experiment=tiny", f"task.dataset_path={dataset_path}",
        "logging.mode=disabled", "training.deterministic=true",
    ]


def compose_train_config(*overrides: str):
    return compose_config(TRAIN_CONFIG, *overrides)


def train_in_process(output_dir, *overrides: str) -> tuple[dict, dict]:
    """Train one process in this one; its final checkpoint state and its initial weights."""
    threads = torch.get_num_threads()  # the tiny preset sets 1 thread for this process
    workspace = TrainDiffusionUnetHybridWorkspace(compose_train_config(*overrides), output_dir)
    initial = {k: v.clone() for k, v in workspace.model.state_dict().items()}
    try:
        workspace.run()
    finally:
        torch.use_deterministic_algorithms(False)
        torch.set_num_threads(threads)
    return load_checkpoint(Path(output_dir) / "checkpoints" / "latest.ckpt").state, initial


def run(cmd: list[str], cwd=REPO, timeout: float = 240, **env: str) -> str:
    proc = subprocess.run(cmd, cwd=cwd, env=process_env(**env), capture_output=True,
                          text=True, timeout=timeout)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output
    return output


def _distance(a: dict, b: dict) -> float:
    """Euclidean distance between the learnt weights (not the normalizer) of two states."""
    keys = [k for k in b if b[k].is_floating_point() and not k.startswith("normalizer.")]
    return torch.sqrt(sum(((a[k].double() - b[k].double()) ** 2).sum() for k in keys)).item()


def assert_trained_alike(state: dict, reference: dict, initial: dict) -> None:
    """Same counters and schedule, the same normalizer, and weights (raw and EMA) whose
    distance is a small fraction of how far training moved them: float rounding, not
    another draw of noise, crops or samples (that would move them as far again).

    (Adam turns a gradient of rounding-noise size, e.g. of a bias the loss is invariant to,
    into a step of up to lr, so a tolerance per weight would say little.)"""
    assert state["counters"]["epoch"] == reference["counters"]["epoch"]
    assert state["counters"]["global_step"] == reference["counters"]["global_step"]
    assert state["lr_scheduler"]["last_epoch"] == reference["lr_scheduler"]["last_epoch"]
    assert state["ema"]["optimization_step"] == reference["ema"]["optimization_step"]
    moved = _distance(reference["model"], initial)
    assert moved > 0.1, "training hardly moved the weights: the comparison would say nothing"
    for part in ("model", "ema_model"):
        assert state[part].keys() == reference[part].keys()
        for key, value in reference[part].items():
            if key.startswith("normalizer.") or not value.is_floating_point():
                assert torch.equal(state[part][key], value), f"{part}.{key}"
        distance = _distance(state[part], reference[part])
        assert distance < 0.01 * moved, f"{part}: {distance:.2e} apart, training moved {moved:.2e}"


def train_py(*args: str) -> list[str]:
    return [sys.executable, str(REPO / "train.py"), *args]


def read_log(run_dir) -> list[dict]:
    return [json.loads(line) for line in (Path(run_dir) / LOG_FILE).read_text().splitlines()]


def evaluate_sweep(sweep_dir) -> str:
    """``eval.py sweep_dir=...``; the combined report's metrics table."""
    run([sys.executable, str(REPO / "eval.py"), f"sweep_dir={sweep_dir}"])
    tables = list(Path(sweep_dir).glob("eval_*/metrics_table.md"))
    assert len(tables) == 1, tables
    return tables[0].read_text()
