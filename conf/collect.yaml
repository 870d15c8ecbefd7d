# Scripted demonstrations in the simulator: python -m diffpour.sim.collect n_episodes=...
# n_episodes is the number of successful demonstrations the store should hold; running the
# command again continues an interrupted collection.
n_episodes: 100
output: data/sim_pouring.zarr
seed_offset: 0
n_workers: 2
render_size: [240, 320]
max_attempts: null     # seeds tried at most in one call (default 3 * missing + 10)
# Perturbed (DART) demonstrations: null, or CommandPerturbation's fields
# (diffpour/sim/perturbation.py), e.g. perturbation='{std: 0.03, time_constant: 0.5}'
perturbation: null

# PouringEnvConfig fields (diffpour/sim/pouring_env.py); add others with +env.<field>=...
env:
  n_grains: [70, 110]        # grains per episode, drawn per seed
  fill_mass: [0.10, 0.30]    # [kg] all grains together, drawn per seed
  grain_friction: [0.3, 0.7]
  torque_noise_std: 0.05     # [Nm] sensor noise per physics step
  torque_lowpass_hz: 20.0    # first-order filter of the torque signal (null: off)
  control_hz: 10.0

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
