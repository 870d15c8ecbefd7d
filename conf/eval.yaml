# eval.py: the training config is composed only to check the overrides given on the
# command line; the checkpoint's own stored config is what gets evaluated.
defaults:
  - train_diffusion_unet_hybrid
  - _self_

checkpoint: ???   # the checkpoint file (replaces the training config's checkpoint settings)
use_ema: true
device: auto
output_dir: ${checkpoint_run_dir:${checkpoint}}/eval_${now:%Y.%m.%d-%H.%M.%S}

hydra:
  run:
    dir: ${output_dir}
