# @package _global_
# The README's main job, sized for a 2-core CPU: collect a few simulated demonstrations
# (first run only), train the force-integrated multi-view policy with the CPU-sized preset,
# then roll it out in the simulator and print the subtask table (thesis Table 5.2 layout).
defaults:
  - cpu_small
  - override /task: sim_pouring
  - override /obs: multi_view_torque

exp_name: quickstart

task:
  dataset_path: data/quickstart_sim_pouring.zarr
  dataset:
    n_demonstrations: 20
  env_runner:
    n_trials: 4
    n_videos: 1
    max_steps: 600

policy:
  num_inference_steps: 20   # DDPM, strided over the thesis's 100-step schedule

training:
  num_epochs: 4
  max_train_steps: 150      # batches per epoch: minutes, not hours, on a CPU
  lr_warmup_steps: 20
  val_every: 1
  sample_every: 4
  rollout_every: 4          # the final epoch ends with the simulated evaluation
  checkpoint_every: 1
