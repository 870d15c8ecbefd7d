"""Evaluate a checkpoint, or every run of a sweep.

    python eval.py checkpoint=PATH [output_dir=DIR] [use_ema=false] [n_trials=20]
    python eval.py sweep_dir=multirun/DATE/TIME_... [n_trials=20]

The policy and the task come from each checkpoint's own config; further overrides
(e.g. ``policy.num_inference_steps=10`` or ``task.dataset_path=heldout.zarr``) apply to it.
Writes ``eval_log.json`` to ``output_dir`` (default: ``eval_<time>`` in the run directory);
a sweep also gets a combined report (subtask table, failure modes, bar chart) in
``<sweep_dir>/eval_<time>``.
"""

import json
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from diffpour.analysis.subtask_report import format_subtask_table
from diffpour.workspace import config_util  # noqa: F401  (registers the config resolvers)
from diffpour.workspace.evaluate import evaluate, evaluate_sweep


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    overrides = list(HydraConfig.get().overrides.task)
    if (cfg.checkpoint is None) == (cfg.sweep_dir is None):
        raise SystemExit("eval.py: give exactly one of checkpoint=PATH or sweep_dir=DIR")
    if cfg.sweep_dir is not None:
        report = evaluate_sweep(cfg, overrides)["report"]
        print(Path(report.get("table", report["metrics_table"])).read_text(encoding="utf-8"))
        print(json.dumps(report, indent=2))
        return
    log = evaluate(cfg, overrides)
    print(json.dumps(log["metrics"], indent=2))
    if "trials" in log:
        print(format_subtask_table({log["obs"]: log["trials"]}))


if __name__ == "__main__":
    main()
