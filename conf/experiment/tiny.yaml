# @package _global_
# Seconds-sized run for tests and smoke checks: tiny images, tiny CNN, tiny UNet, few steps.
defaults:
  - override /rgb_model: tiny_cnn

exp_name: tiny

task:
  image_shape: [3, 48, 64]
  dataset:
    val_ratio: 0.25

crop_shape: [44, 58]

policy:
  num_inference_steps: 8
  diffusion_step_embed_dim: 16
  down_dims: [16, 32]
  kernel_size: 3
  n_groups: 4

dataloader:
  batch_size: 8
  num_workers: 0

val_dataloader:
  batch_size: 8
  num_workers: 0

training:
  num_threads: 1          # a tiny model gains nothing from more; a busy machine loses a lot
  num_epochs: 2
  lr_warmup_steps: 2
  max_train_steps: 3
  max_val_steps: 2
  val_every: 1
  sample_every: 1
  rollout_every: 1
  checkpoint_every: 1
  tqdm_interval_sec: 0.0

checkpoint:
  topk:
    k: 2
