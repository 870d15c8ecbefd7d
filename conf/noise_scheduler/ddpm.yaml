# @package policy.noise_scheduler
# The thesis's sampler (Appendix A): DDPM, 100 steps, squared-cosine schedule, epsilon.
_target_: diffusers.DDPMScheduler
num_train_timesteps: 100
beta_start: 0.0001
beta_end: 0.02
beta_schedule: squaredcos_cap_v2
variance_type: fixed_small
clip_sample: true
prediction_type: epsilon
