"""Train a diffusion policy: ``python train.py [obs=...] [task=...] [+experiment=...] [key=value]``.

Ablation sweep (one run directory per variant):
    python train.py -m obs=single_view,multi_view,multi_view_torque
"""

import hydra
from omegaconf import DictConfig

from diffpour.workspace import config_util


@hydra.main(version_base="1.3", config_path="conf", config_name="train_diffusion_unet_hybrid")
def main(cfg: DictConfig) -> None:
    config_util.apply_obs_variant(cfg)
    workspace_cls = hydra.utils.get_class(cfg._target_)
    workspace = workspace_cls(cfg)
    workspace.run()


if __name__ == "__main__":
    main()
