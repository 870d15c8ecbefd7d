# Runs a sweep's jobs side by side on this machine, n_jobs at a time, each in its own
# worker process (hydra-joblib-launcher), in the usual sweep directory layout.
#   python train.py -m hydra/launcher=local_parallel hydra.launcher.n_jobs=3 \
#       obs=single_view,multi_view,multi_view_torque training.num_threads=2
# Give each job its share of the cores (training.num_threads); the jobs share the GPU.
defaults:
  - joblib
  - _self_

n_jobs: 2
