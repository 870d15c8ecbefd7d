# Simulated dual-arm pouring (MuJoCo, diffpour/sim): the default task. Its demonstrations
# come from the scripted expert; the store is generated on first use when missing.
defaults:
  # The robot's action safety filter, for the rollouts below (switched off there).
  - /safety@env_runner.safety: iiwa7
  - /safety@eval_runner.safety: iiwa7
  - _self_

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
    object_state:               # simulator ground truth: source, target pose [x y z qw qx qy qz]
      shape: [14]
      type: low_dim
    ee_pose:                    # TCP pose per arm from the joints (derived, not stored)
      shape: [18]
      type: low_dim
    hand_to_object:             # each TCP to its container, arm base frame (derived, not stored)
      shape: [6]
      type: low_dim
    pour_progress:              # held mass left, right [kg], poured fraction (computed per episode)
      shape: [3]
      type: low_dim
  action:
    shape: [16]
    joint_dims: 14              # leading dims that are joint positions (as in robot_state)

dataset:
  _target_: diffpour.dataset.sim_pouring_dataset.make_sim_pouring_dataset
  dataset_path: ${task.dataset_path}
  shape_meta: ${shape_meta}
  n_demonstrations: 100       # collected on first use (python -m diffpour.sim.collect does the same)
  collect_workers: 2
  collect_seed_offset: 0
  # {n_demonstrations, seed_offset, settings}, or a list of such groups: that many of them
  # perturbed demonstrations (python -m diffpour.sim.collect perturbation=SETTINGS),
  # collected after the plain ones, group by group
  perturbed: null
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

# Closed-loop rollouts in the simulator on fixed evaluation seeds (disjoint from the
# collection seeds), scored with the thesis's subtasks. A trial ends at success, at its first
# failure label (its failure mode), or after max_steps control steps.
env_runner:
  _target_: diffpour.env_runner.sim_pouring_runner.SimPouringRunner
  _convert_: all
  shape_meta: ${shape_meta}
  n_obs_steps: ${n_obs_steps}
  n_action_steps: ${n_action_steps}
  n_latency_steps: ${n_latency_steps}
  torque_representation: ${obs.torque_representation}
  progress: ${oc.select:obs.progress,null}
  frame_codec: jpeg              # renders go through the store's codec, as the training frames did
  n_trials: 4
  seed_start: 1000000
  max_steps: 900
  n_workers: 2
  n_videos: 1
  num_inference_steps: null     # null: the policy's own (policy.num_inference_steps)
  env_kwargs:                   # PouringEnvConfig fields; cameras render at shape_meta's size
    terminate_on_failure: true
  safety:                       # conf/safety/iiwa7.yaml; true: commands filtered as on the
    enabled: false              # robot, interventions counted in rollout_log.json

# eval.py: the same rollouts over the thesis's 20 trials, with videos of the first few.
eval_runner:
  _target_: diffpour.env_runner.sim_pouring_runner.SimPouringRunner
  _convert_: all
  shape_meta: ${shape_meta}
  n_obs_steps: ${n_obs_steps}
  n_action_steps: ${n_action_steps}
  n_latency_steps: ${n_latency_steps}
  torque_representation: ${obs.torque_representation}
  progress: ${oc.select:obs.progress,null}
  frame_codec: jpeg              # renders go through the store's codec, as the training frames did
  n_trials: 20
  seed_start: 1000000
  max_steps: 900
  n_workers: 2
  n_videos: 3
  keep_failure_poses: false      # each failed trial's per-step pour pose in eval_log.json (failure.poses)
  num_inference_steps: null
  env_kwargs: ${task.env_runner.env_kwargs}
  safety:                       # as above; eval.py ... task.eval_runner.safety.enabled=true
    enabled: false
