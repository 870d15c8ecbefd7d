# Key-event segmentation of demonstrations from joint torque:
#   python -m diffpour.force.segment_dataset dataset=data/sim_pouring.zarr
# writes <output_dir>/events/episode_XXXX.json, plots/episode_XXXX.png and events.json.
dataset: ???
output_dir: null  # null: the Hydra run directory
# progress (the poured fraction from the torques, timed by the pouring arm's starts from
# rest; offline) | joint (one joint's torque peaks) | multi_joint (synchronized extrema)
method: progress
episodes: null  # list of episode indices; null: all
plot: true

# Detector settings. The library's defaults are the thesis's method (the three most prominent
# extrema of joint 7); these are tuned on simulated demonstrations, where motion onset is the
# first (small) departure from rest and events are timed half-way up their flank.
segmentation:
  arm: left  # the pouring arm
  joint: 7  # 1-based joint read by the single-joint detector
  joints: [1, 2, 3, 4, 5, 6, 7]  # joints of the multi-joint detector
  smoothing: savgol  # savgol | gaussian | none
  smoothing_window_s: 1.0
  signal: torque  # torque (its extrema) | rate (peaks of |d torque / dt|)
  polarity: both  # both | max | min
  prominence: 0.05  # fraction of the smoothed signal's 1..99 % range
  min_prominence: 0.05  # absolute floor [Nm]
  min_distance_s: 1.0
  n_events: 3
  selection: first_then_prominence  # | prominence (the n most prominent)
  timing: rise  # rise (half-way up the flank) | peak
  sync_tolerance_s: 0.5
  min_joints: 2
  default_dt: 0.1  # step length when a dataset has no timestamps
  # method progress: uses the progress block below
  rest_speed: 0.01  # [rad/s] the pouring arm's fastest joint at rest
  min_rest_s: 0.3  # a start from rest follows at least this long a rest
  start_fraction: 0.1  # poured fraction at which the grains flow
  end_fraction: 0.98  # of the final poured fraction: the source is empty
  pour_lookback_s: 8.0  # the tilt starts at most this long before the flow

# Held mass of both arms, poured fraction and rho from joint torques
# (diffpour.force.progress.ProgressConfig; bench_force_payload.py scores it). The recording's
# servo settings must be the simulator's that recorded it (PouringEnvConfig).
progress:
  load: servo                # servo (the control periods replayed) | gravity (tau - g(q))
  control_hz: 10.0           # PouringEnvConfig.control_hz
  interpolate_targets: false  # PouringEnvConfig.interpolate_targets
  lowpass_hz: 20.0           # PouringEnvConfig.torque_lowpass_hz
  iterations: 3              # Gauss-Newton iterations per control period
  carry_payload: true        # the replay carries the last held mass's inertia
  mode: point                # point mass at the TCP | free_com (+ horizontal COM offset)
  window: 3                  # steps per mass fit: the current one and those before it
  max_fit_residual: 0.2      # [Nm] RMS misfit above which a step is no measurement
  min_sensitivity: 0.5       # [Nm/kg]
  gripper_closed: 0.5
  lift_fraction: 0.5         # of the empty source: the left arm has lifted it
  reference_delay_s: 1.0     # after the lift, before the fill is measured
  reference_s: 1.0           # steps measured for the fill, each slower than
  reference_speed: 0.05      # [rad/s] the left arm's fastest joint
  # container masses: a dataset's attrs (source_/target_container_mass) override these
  source_container_mass: 0.12
  target_container_mass: 0.12

# Ground truth from data/phase (simulated datasets): phases by name (the dataset's
# attrs["phase_names"], else the scripted expert's) or by id. Motion onset = the pouring arm
# leaves the idle phases (the right arm moves first); pour start / end = the pour phases
# begin / end (tilting in, waiting until empty).
ground_truth:
  idle_phases: [RIGHT_REACH, RIGHT_GRASP, RIGHT_LIFT]
  pour_phases: [POUR, WAIT]

hydra:
  run:
    dir: outputs/segment/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
