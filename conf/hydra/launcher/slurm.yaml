# Sweeps on a Slurm cluster: every run of `train.py -m ...` is one Slurm job
# (hydra-submitit-launcher), in the usual sweep directory layout.
#   python train.py -m hydra/launcher=slurm hydra.launcher.partition=gpu \
#       hydra.launcher.gpus_per_node=4 obs=single_view,multi_view,multi_view_torque
# A job of several GPUs runs one training process per GPU, data-parallel as under torchrun
# (dataloader.batch_size is per process). The plugin's other keys (account, qos,
# constraint, max_num_timeout, ...) override as hydra.launcher.KEY=VALUE; sbatch options
# it has no key for go in hydra.launcher.additional_parameters.
defaults:
  - submitit_slurm
  - _self_

partition: null        # sbatch --partition (the cluster's default when null)
gpus_per_node: 1       # GPUs of each job (one node)
tasks_per_node: ${.gpus_per_node}  # one training process per GPU
cpus_per_task: 8       # loader workers and simulator rollouts of each process
mem_gb: 64             # memory of each job's node
timeout_min: 1440      # wall time of each job; rerun the sweep to resume from latest.ckpt
