# @package _global_
# The README's main job: the CPU-sized preset on the dataset the quickstart prepares.
defaults:
  - cpu_small

exp_name: quickstart

task:
  dataset_path: data/quickstart_pouring.zarr

training:
  num_epochs: 5
  val_every: 1
  sample_every: 5
  checkpoint_every: 1
