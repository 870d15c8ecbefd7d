# @package _global_
# CPU-sized preset: images resized to 96x128 (86x115 crops), a small CNN per camera instead
# of ResNet-18 (rgb_model=resnet18 restores it, at several times the cost), a small UNet;
# the thesis's temporal setup, diffusion schedule and optimizer.
defaults:
  - override /rgb_model: small_cnn

exp_name: cpu_small

task:
  image_shape: [3, 96, 128]

crop_shape: [86, 115]

policy:
  down_dims: [64, 128, 256]

dataloader:
  batch_size: 16
  num_workers: 1

val_dataloader:
  batch_size: 16
  num_workers: 1

training:
  num_epochs: 30
  lr_warmup_steps: 50
  val_every: 5
  sample_every: 5
  rollout_every: 10
  checkpoint_every: 5
