# @package policy.noise_scheduler
# DDIM over the same noise schedule as ddpm.yaml: a DDPM-trained policy samples with it
# unchanged, in far fewer steps (e.g. policy.num_inference_steps=10).
_target_: diffusers.DDIMScheduler
num_train_timesteps: 100
beta_start: 0.0001
beta_end: 0.02
beta_schedule: squaredcos_cap_v2
clip_sample: true
set_alpha_to_one: true
steps_offset: 0
prediction_type: epsilon
