# @package _global_
# Full-size thesis run (Appendix A): 3x240x320 images, 216x288 crops, UNet [256, 512, 1024],
# batch 64, 3000 epochs. Needs a CUDA GPU; on one modern GPU expect many hours.
exp_name: thesis

dataloader:
  batch_size: 64
  num_workers: 8
  pin_memory: true
  persistent_workers: true

val_dataloader:
  batch_size: 64
  num_workers: 8
  pin_memory: true
  persistent_workers: true

training:
  device: auto
  num_epochs: 3000
  checkpoint_every: 50
  rollout_every: 50
