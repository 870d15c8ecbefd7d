"""Evaluate a checkpoint: ``python eval.py checkpoint=PATH [output_dir=DIR] [use_ema=false]``.

The policy and the task come from the checkpoint's own config; further overrides
(e.g. ``policy.num_inference_steps=10`` or ``task.dataset_path=heldout.zarr``) apply to it.
Writes ``eval_log.json`` to ``output_dir`` (default: ``eval_<time>`` in the run directory).
"""

import json

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from diffpour.workspace import config_util  # noqa: F401  (registers the config resolvers)
from diffpour.workspace.evaluate import evaluate


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    log = evaluate(cfg, list(HydraConfig.get().overrides.task))
    print(json.dumps(log["metrics"], indent=2))


if __name__ == "__main__":
    main()
