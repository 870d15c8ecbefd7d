# Real dual-arm KUKA pouring demonstrations (zarr replay buffer, schema in the README).
name: kuka_pouring

dataset_path: data/kuka_pouring.zarr
image_shape: [3, 240, 320]

# The tool on each flange, for the gravity model of the residual torque
# (obs=multi_view_residual_torque; README "Force analysis"): sim_gripper (the simulator's
# 1.00 kg gripper), null (a bare flange, or a tool the recorded torque already excludes), or
# {mass: KG, com: [X, Y, Z], inertia: [IXX, IYY, IZZ], tcp: [X, Y, Z]} in flange axes [m].
tool:
  left: sim_gripper
  right: sim_gripper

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
    ee_pose:                    # TCP pose per arm from the joints (derived, not stored)
      shape: [18]
      type: low_dim
    pour_progress:              # held mass left, right [kg], poured fraction (computed per episode)
      shape: [3]
      type: low_dim
  action:
    shape: [16]
    joint_dims: 14              # leading dims that are joint positions (as in robot_state)

dataset:
  _target_: diffpour.dataset.pouring_image_dataset.PouringImageDataset
  dataset_path: ${task.dataset_path}
  shape_meta: ${shape_meta}
  horizon: ${horizon}
  n_obs_steps: ${n_obs_steps}
  n_action_steps: ${n_action_steps}
  n_latency_steps: ${n_latency_steps}
  seed: 42
  val_ratio: 0.1
  max_train_episodes: null
  in_memory: true
  rgb_dtype: uint8              # frames leave the loader as bytes (4x less to move); the policy maps them
  torque_representation: ${obs.torque_representation}
  action_representation: ${action_representation}
  progress: ${oc.select:obs.progress,null}  # pour_progress settings (an obs variant's)
  progress_cache_dir: data/cache/pour_progress  # its values per episode, computed once
  progress_workers: 2           # processes that compute the episodes not kept yet
  tool: ${task.tool}

# Real data has no simulator: nothing to roll out during training.
env_runner:
  _target_: diffpour.env_runner.base_runner.NullRunner

# eval.py: offline action error on the validation episodes.
eval_runner:
  _target_: diffpour.env_runner.offline_eval.OfflineActionErrorRunner
  episodes: val           # val | all (all: e.g. a held-out recording given by task.dataset_path)
  dataset: ${task.dataset}
  window_stride: ${n_action_steps}
  max_windows: null
  batch_size: 32
