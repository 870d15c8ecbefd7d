# eval.py: the training config is composed only to check the overrides given on the
# command line; the checkpoint's own stored config is what gets evaluated.
defaults:
  - train_diffusion_unet_hybrid
  - _self_

checkpoint: null  # one checkpoint file, or
sweep_dir: null   # a `train.py -m` sweep directory: every run is evaluated, one report
use_ema: true
device: auto
n_trials: null    # simulation rollouts: number of evaluation seeds (task's default when null)
output_dir: ${eval_base_dir:${checkpoint},${sweep_dir}}/eval_${now:%Y.%m.%d-%H.%M.%S}

hydra:
  run:
    dir: ${output_dir}
