"""Evaluate a checkpoint with the policy and task of its own stored config.

eval.py composes the training config only to parse and check the overrides a user gives;
those overrides (and nothing else from the current config files) are applied on top of the
config stored in the checkpoint, so a checkpoint evaluates as it was trained.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from hydra import initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf, open_dict

from diffpour.analysis.ablation_report import (
    find_sweep_runs,
    write_ablation_report,
    write_metrics_table,
)
from diffpour.common.atomic_write import atomic_write_json
from diffpour.common.checkpoint import load_checkpoint
from diffpour.common.config import instantiate
from diffpour.policy.loading import config_from_checkpoint, load_policy
from diffpour.workspace.config_util import CONF_DIR, resolve_device

EVAL_LOG = "eval_log.json"
EVAL_CONFIG = "eval_config.yaml"
# Keys of conf/eval.yaml itself; every other override changes the checkpoint's config.
EVAL_KEYS = frozenset({"checkpoint", "sweep_dir", "output_dir", "use_ema", "device", "n_trials"})


def config_groups(overrides: list[str]) -> dict[str, str]:
    """The config groups of eval.py's config, each by the key that overrides it (``obs``,
    ``rgb_model``, ``safety@task.eval_runner.safety``), with the node its option fills
    (``policy.obs_encoder.rgb_model``; '' for a ``_global_`` one such as ``experiment``).

    Hydra's defaults list for ``overrides`` says it: eval.py's own Hydra when it runs, else
    one on the repository's conf/ (evaluate() called from Python).
    """
    def defaults():
        loader = GlobalHydra.instance().config_loader()
        return loader.compute_defaults_list("eval", overrides, RunMode.RUN).defaults

    if GlobalHydra.instance().is_initialized():
        entries = defaults()
    else:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            entries = defaults()
    groups = {}
    for entry in entries:
        group = entry.config_path.rpartition("/")[0]
        if group and not group.startswith("hydra"):
            # A group option with its own defaults list (task/*) appears as its _self_ entry,
            # which has no override key of its own.
            groups[entry.override_key or group] = entry.package
    return groups


def apply_overrides(train_cfg: DictConfig, composed: DictConfig, overrides: list[str]) -> list[str]:
    """Apply the user's overrides, as ``composed`` resolved them, to ``train_cfg`` in place.

    Returns the overrides applied. A config group (``task=...``, ``rgb_model=...``) replaces
    the whole node it fills; one that fills the root (``+experiment=...``) is refused because
    it changes many keys at once.
    """
    groups = config_groups(overrides)
    parsed = OverridesParser.create().parse_overrides(overrides)
    applied = []

    def group_key(override) -> str:
        name = override.key_or_group
        return name if override.package is None else f"{name}@{override.package}"

    # Whole groups first so that a key override inside them (task.dataset_path=...) wins.
    parsed.sort(key=lambda o: group_key(o) not in groups)
    for override in parsed:
        key = override.key_or_group
        if key in EVAL_KEYS or key.startswith("hydra"):
            continue
        node_key = groups.get(group_key(override), key)
        if node_key == "":
            raise ValueError(
                f"eval.py evaluates a checkpoint with its own config; {override.input_line} "
                "would change many keys at once. Override single keys instead "
                "(e.g. policy.num_inference_steps=10)."
            )
        if override.is_delete():
            OmegaConf.update(train_cfg, node_key, None, force_add=True)
        else:
            value = OmegaConf.select(composed, node_key)
            if isinstance(value, DictConfig):
                value = OmegaConf.to_container(value, resolve=False)
            OmegaConf.update(train_cfg, node_key, value, merge=False, force_add=True)
        applied.append(override.input_line)
    return applied


def _shape_summary(shape_meta: DictConfig | dict) -> dict[str, Any]:
    meta = OmegaConf.to_container(shape_meta, resolve=True) if isinstance(
        shape_meta, DictConfig
    ) else shape_meta
    summary = {key: list(value["shape"]) for key, value in meta["obs"].items()}
    summary["action"] = list(meta["action"]["shape"])
    return summary


def check_fits(trained_cfg: DictConfig, cfg: DictConfig, applied: list[str], source: str) -> None:
    """Refuse overrides that give the policy other observations or actions than it learnt."""
    trained = _shape_summary(trained_cfg.shape_meta)
    requested = _shape_summary(cfg.shape_meta)
    # Same shapes but another torque representation would feed the policy foreign inputs.
    trained["torque_representation"] = trained_cfg.obs.get("torque_representation", "raw")
    requested["torque_representation"] = cfg.obs.get("torque_representation", "raw")
    # The weights predict actions in the representation they were trained with.
    trained["action_representation"] = trained_cfg.policy.get("action_representation", "absolute")
    requested["action_representation"] = cfg.policy.get("action_representation", "absolute")
    # ... and regress the target of their prediction type (noise_scheduler=ddim brings its own).
    trained["prediction_type"] = trained_cfg.policy.noise_scheduler.get("prediction_type")
    requested["prediction_type"] = cfg.policy.noise_scheduler.get("prediction_type")
    if trained != requested:
        raise ValueError(
            f"{source} was trained with obs={trained_cfg.obs.name} on task "
            f"{trained_cfg.task.name} (observation and action shapes {trained}); the "
            f"overrides {applied} ask for {requested}. A policy is evaluated on the "
            "observations it was trained on: drop those overrides or pick a checkpoint of "
            "that variant."
        )


def evaluate(eval_cfg: DictConfig, overrides: list[str]) -> dict[str, Any]:
    """Run the task's evaluation for ``eval_cfg.checkpoint``; write and return the log."""
    # Without checkpoint=..., the key still holds the training config's checkpoint settings.
    if not isinstance(eval_cfg.get("checkpoint"), str):
        raise ValueError("no checkpoint given: python eval.py checkpoint=PATH")
    checkpoint_path = Path(eval_cfg.checkpoint)
    source = f"checkpoint {checkpoint_path}"
    checkpoint = load_checkpoint(checkpoint_path)
    trained_cfg = config_from_checkpoint(checkpoint, resolved=True)
    cfg = config_from_checkpoint(checkpoint)
    applied = apply_overrides(cfg, eval_cfg, overrides)
    check_fits(trained_cfg, cfg, applied, source)

    output_dir = Path(eval_cfg.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    (output_dir / EVAL_CONFIG).write_text(OmegaConf.to_yaml(cfg, resolve=True), encoding="utf-8")

    device = resolve_device(eval_cfg.device)
    # Overrides that change the network (rgb_model=..., policy.down_dims=...) are applied
    # too; the weights then do not fit, and the error names them.
    weights_source = f"{source} with the overrides {applied}" if applied else source
    policy = load_policy(checkpoint, cfg, use_ema=eval_cfg.use_ema, source=weights_source)
    policy = policy.to(device)
    runner_cfg = cfg.task.get("eval_runner") or cfg.task.env_runner
    runner_kwargs = {"output_dir": str(output_dir)}
    if eval_cfg.get("n_trials") is not None:
        if "n_trials" not in runner_cfg:
            raise ValueError(
                f"n_trials={eval_cfg.n_trials} applies to simulation rollouts, but {source} "
                f"(task {cfg.task.name}) evaluates with {runner_cfg._target_}"
            )
        runner_kwargs["n_trials"] = int(eval_cfg.n_trials)
    runner = instantiate(runner_cfg, **runner_kwargs)
    torch.manual_seed(int(cfg.training.seed))
    metrics = runner.run(policy)

    counters = checkpoint.state.get("counters", {})
    log = {
        "checkpoint": str(checkpoint_path.resolve()),
        "epoch": counters.get("epoch"),
        "global_step": counters.get("global_step"),
        "train_minutes": (counters["train_seconds"] / 60.0 if "train_seconds" in counters
                          else None),
        "use_ema": bool(eval_cfg.use_ema),
        "task": cfg.task.name,
        "obs": cfg.obs.name,
        "overrides": applied,
        "runner": runner_cfg._target_,
        "metrics": metrics,
    }
    # Rollout runners keep per-trial outcomes (subtasks, failure mode, seed, latency).
    log.update(getattr(runner, "last_summary", None) or {})
    atomic_write_json(output_dir / EVAL_LOG, log)
    return log


def evaluate_sweep(eval_cfg: DictConfig, overrides: list[str]) -> dict[str, Any]:
    """Evaluate every run of a ``train.py -m`` sweep and write one combined report.

    Each run is evaluated into ``<run>/<output_dir name>``; the report (Table 5.2 layout
    with one row per run, failure modes, a bar chart) goes to ``eval_cfg.output_dir``.
    """
    runs = find_sweep_runs(eval_cfg.sweep_dir)
    report_dir = Path(eval_cfg.output_dir)
    logs, trials = {}, {}
    for label, checkpoint in runs.items():
        run_cfg = eval_cfg.copy()
        with open_dict(run_cfg):
            run_cfg.checkpoint = str(checkpoint)
            run_cfg.output_dir = str(checkpoint.parent.parent / report_dir.name)
        logs[label] = evaluate(run_cfg, overrides)
        if "trials" in logs[label]:
            trials[label] = logs[label]["trials"]
    paths = write_metrics_table({label: log["metrics"] for label, log in logs.items()}, report_dir)
    if trials:
        paths.update(write_ablation_report(trials, report_dir))
    return {"runs": logs, "report": {name: str(path) for name, path in paths.items()}}
