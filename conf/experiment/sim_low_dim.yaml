# @package _global_
# Low-dimensional policy in the simulator (obs=low_dim_ee_progress: joint state, raw torque,
# the containers' poses, each hand's pose from forward kinematics and the pour's progress
# estimated from the torques; no cameras), sized for a 2-core CPU:
# reports/study_sim_low_dim.md lists what each setting measured
# (reports/study_sim_low_dim_notes.md says why). Absolute joint targets and training-time
# noise on the joint state, hand poses and torque made the grasps (rows C -> D, twice D's
# noise: row G). 260 demonstrations of simulator version 6: 100 plain, 80 with the left
# reach's commands perturbed (faded out near the grasp, shoves refused), 80 with the left
# arm's commands perturbed by 0.01 rad while it carries, pours and turns upright (DART where
# the policy failed); 20 epochs (41 minutes on a 2-core AMD EPYC), closing gripper commands
# executed fully closed. Row R: 2 and 4 successes of 20 on seeds 1,000,000-019 and
# 2,000,000-019 (6 on 3,000,000-019); its replicate R1 (training.seed=1): 3 and 5; row P,
# without the pour's perturbed demonstrations: 0 and 1.
#
#   python train.py +experiment=sim_low_dim
#   python eval.py checkpoint=outputs/.../checkpoints/latest.ckpt
#
# Training stops after training.max_train_minutes (resume continues to num_epochs); the
# cosine schedule is sized by num_epochs, so keep the two consistent on another machine.
defaults:
  - override /task: sim_pouring
  - override /obs: low_dim_ee_progress

exp_name: sim_low_dim

task:
  dataset_path: data/sim_pouring_low_dim_v6_dart_pour.zarr   # simulator version 6
  dataset:
    n_demonstrations: 260     # 100 plain (seeds 0-), then the perturbed groups below
    perturbed:                # groups, collected in this order after the plain ones
      - n_demonstrations: 80  # the left reach (the collector's fade and shove limit)
        seed_offset: 100
        settings: {std: 0.03, time_constant: 0.5}   # rad, s
      - n_demonstrations: 80  # the carry, the pour and the turn upright
        seed_offset: 300
        settings: {std: 0.01, time_constant: 0.5, phases: [APPROACH, POUR, WAIT, UPRIGHT]}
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
    robot_state: 0.1
    ee_pose: 0.1
    joint_torque: 0.2
  num_inference_steps: 100
  noise_scheduler:
    prediction_type: sample
  # Closing commands executed fully closed: as predicted (0.93-0.98 late in a trial) the
  # simulated gripper let the source slip (row N: 17 left grasps, 3 pours, 0 successes;
  # closed: 18, 5, 2).
  gripper_close_threshold: 0.5

dataloader:
  batch_size: 128             # row A of the study: 0.35 s per step on 2 cores
  num_workers: 0              # low-dim windows are cheap; a worker would take a core

val_dataloader:
  batch_size: 128
  num_workers: 0

optimizer:
  lr: 3.0e-4

training:
  num_epochs: 20              # 920 steps each at batch 128; the budget ends it on a slow host
  max_train_minutes: 45
  lr_warmup_steps: 300
  val_every: 5
  sample_every: 5
  rollout_every: 100000       # rollouts cost training time here: evaluate with eval.py
  checkpoint_every: 5

checkpoint:
  snapshot_every_minutes: 15
