# @package _global_
# Low-dimensional policy in the simulator (obs=low_dim_ee: joint state, raw torque, the
# containers' poses and each hand's pose from forward kinematics; no cameras), sized for a
# 2-core CPU: row D of the study in reports/study_sim_low_dim.md, which lists what each
# setting measured (reports/study_sim_low_dim_notes.md says why): absolute joint targets and
# training-time noise on the joint state, hand poses and torque grasped the empty container
# in 19 of 20 trials at 5,130 steps (20 of 20, 3 left grasps and 1 pour started at 7,524),
# where relative targets without noise (row B) did in 6. On the current simulator's
# demonstrations (row E): 20 right and 6 left grasps of 20 after 35.5 training minutes on 2
# cores; 27 epochs (row F, 40.5 minutes) did no better.
#
#   python train.py +experiment=sim_low_dim
#   python eval.py checkpoint=outputs/.../checkpoints/latest.ckpt
#
# Training stops after training.max_train_minutes (resume continues to num_epochs); the
# cosine schedule is sized by num_epochs, so keep the two consistent on another machine.
defaults:
  - override /task: sim_pouring
  - override /obs: low_dim_ee

exp_name: sim_low_dim

task:
  dataset_path: data/sim_pouring_low_dim.zarr
  dataset:
    n_demonstrations: 100
  env_runner:
    n_trials: 20

# Absolute joint targets (the thesis's): with targets relative to the current joints the
# policy's reach barely followed the container (row B).
action_representation: absolute

policy:
  down_dims: [64, 128, 256]   # measured s/step on 2 cores: see the study report
  # Noise on the inputs that carry the motion under way (normalised units): without it the
  # policy continues the demonstrated motion and hardly reads where the container is
  # (python -m diffpour.analysis.object_sensitivity CHECKPOINT measures it).
  obs_noise:
    robot_state: 0.05
    ee_pose: 0.05
    joint_torque: 0.1
  num_inference_steps: 100
  noise_scheduler:
    prediction_type: sample

dataloader:
  batch_size: 128             # row A of the study: 0.35 s per step on 2 cores
  num_workers: 0              # low-dim windows are cheap; a worker would take a core

val_dataloader:
  batch_size: 128
  num_workers: 0

optimizer:
  lr: 3.0e-4

training:
  num_epochs: 22              # with batch 128, the cosine schedule ends near the budget
  max_train_minutes: 45
  lr_warmup_steps: 300
  val_every: 5
  sample_every: 5
  rollout_every: 100000       # rollouts cost training time here: evaluate with eval.py
  checkpoint_every: 5

checkpoint:
  snapshot_every_minutes: 15
