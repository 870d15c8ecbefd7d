"""Train a diffusion policy: ``python train.py [obs=...] [task=...] [+experiment=...] [key=value]``.

Ablation sweep (one run directory per variant; hydra/launcher=local_parallel runs the jobs
side by side, hydra/launcher=slurm submits them to a Slurm cluster):
    python train.py -m obs=single_view,multi_view,multi_view_torque

Data-parallel training on N GPUs of one machine (dataloader.batch_size is per rank):
    torchrun --nproc_per_node=N train.py [key=value ...]
"""

import sys

import hydra
from omegaconf import DictConfig

from diffpour.common import distributed
from diffpour.workspace import config_util, launchers  # noqa: F401  (config_util: resolvers)


@hydra.main(version_base="1.3", config_path="conf", config_name="train_diffusion_unet_hybrid")
def main(cfg: DictConfig) -> None:
    workspace_cls = hydra.utils.get_class(cfg._target_)
    workspace = workspace_cls(cfg)
    workspace.run()
    distributed.shutdown()


if __name__ == "__main__":
    launchers.check_command_line(sys.argv[1:])
    # torchrun's ranks join their process group before Hydra names the run directory, so
    # that they all resolve the same one (${launch_time:...} in the config).
    distributed.init()
    main()
