# Simulated dual-arm pouring (MuJoCo, diffpour/sim): the default task. Its demonstrations
# come from the scripted expert; the store is generated on first use when missing.
name: sim_pouring

dataset_path: data/sim_pouring.zarr
image_shape: [3, 240, 320]

# Every observation key this task provides; the obs variant selects from them.
shape_meta:
  obs:
    camera_0:
      shape: ${task.image_shape}
      type: rgb
    camera_1:
      shape: ${task.image_shape}
      type: rgb
    camera_2:
      shape: ${task.image_shape}
      type: rgb
    robot_state:
      shape: [16]
      type: low_dim
    joint_torque:
      shape: [14]
      type: low_dim
  action:
    shape: [16]

dataset:
  _target_: diffpour.sim.dataset.make_sim_pouring_dataset
  dataset_path: ${task.dataset_path}
  shape_meta: ${shape_meta}
  n_demonstrations: 100       # collected on first use (python -m diffpour.sim.collect does the same)
  collect_workers: 2
  collect_seed_offset: 0
  horizon: ${horizon}
  n_obs_steps: ${n_obs_steps}
  n_action_steps: ${n_action_steps}
  n_latency_steps: ${n_latency_steps}
  seed: 42
  val_ratio: 0.1
  max_train_episodes: null
  in_memory: true
  torque_representation: raw

# Closed-loop rollouts in the simulator come with the sim env runner; until it is wired in,
# no rollouts run during training.
env_runner:
  _target_: diffpour.env_runner.base_runner.NullRunner

# eval.py: offline action error on the validation episodes.
eval_runner:
  _target_: diffpour.env_runner.offline_eval.OfflineActionErrorRunner
  episodes: val
  window_stride: ${n_action_steps}
  max_windows: null
  batch_size: 32
