"""Checks of a ``train.py`` command line before Hydra starts.

A sweep launcher comes from a Hydra plugin package; without it Hydra only says that the
config option is unknown, so the missing package is named here. A sweep started under
torchrun would run the whole sweep on every rank, so it is refused.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Mapping, Sequence

SUBMITIT = ("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher")
JOBLIB = ("hydra_plugins.hydra_joblib_launcher", "hydra-joblib-launcher")
# hydra/launcher option -> (plugin module, the package that provides it)
PLUGINS = {
    "slurm": SUBMITIT,
    "submitit_slurm": SUBMITIT,
    "submitit_local": SUBMITIT,
    "local_parallel": JOBLIB,
    "joblib": JOBLIB,
}


def _importable(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def check_command_line(argv: Sequence[str], env: Mapping[str, str] = os.environ) -> None:
    """Raise SystemExit naming what is wrong with ``argv`` (train.py's arguments)."""
    multirun = any(arg in ("-m", "--multirun") for arg in argv)
    if multirun and env.get("WORLD_SIZE", "1") != "1":
        raise SystemExit(
            "train.py -m under torchrun (WORLD_SIZE="
            f"{env['WORLD_SIZE']}): every rank would run the whole sweep. Start one run "
            "per torchrun, or sweep with hydra/launcher=slurm hydra.launcher.gpus_per_node=N "
            "(each job then trains on N GPUs)."
        )
    for arg in argv:
        key, _, option = arg.partition("=")
        if key.lstrip("+~") != "hydra/launcher" or option not in PLUGINS:
            continue
        module, package = PLUGINS[option]
        if not _importable(module):
            raise SystemExit(
                f"hydra/launcher={option} needs the Hydra plugin {package}, which is not "
                f"installed: pip install {package} (make venv installs it)"
            )
