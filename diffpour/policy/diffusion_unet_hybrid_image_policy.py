"""Diffusion Policy: multi-camera ResNet features + low-dim state condition a FiLM UNet.

Training (``compute_loss``): normalise the window, encode the first ``n_obs_steps``
observations into one flat global condition (B, n_obs_steps * D), noise the normalised
action chunk at a random diffusion step and regress the scheduler's target (the noise for
``prediction_type="epsilon"``, the clean chunk for ``"sample"``, the velocity for
``"v_prediction"``).

Inference (``predict_action``): encode the last ``n_obs_steps`` observations, denoise a
Gaussian chunk of ``horizon`` actions with the scheduler (DDPM by default, DDIM or any
diffusers scheduler with the same API), unnormalise. The executed chunk is
``action_pred[:, start : start + n_action_steps]`` with
``start = n_obs_steps - 1 + n_latency_steps`` (the first action after the current
observation, shifted by the expected latency). After each call ``last_timing`` holds the
wall-clock seconds spent encoding (``encoder_s``), denoising (``denoise_s``) and in total.

``action_representation="relative"``: the model predicts joint targets relative to the
current joint position (``robot_state`` at the last observation step); ``compute_loss``
converts the batch's absolute targets and ``predict_action`` converts back, so callers only
see absolute targets (``diffpour.model.common.action_representation``).

``cache_frames=True``: ``predict_action`` encodes each camera frame once and reuses its
features while it stays in the observation history (``diffpour.model.vision.frame_cache``):
a caller that adds one frame per call saves (n_obs_steps - 1) / n_obs_steps of the image
encoding. ``reset()`` clears the cache (call it between episodes).

Inference precision: the UNet may be converted to bfloat16 (``policy.model.to(torch.bfloat16)``)
to halve the weight traffic of each denoising step; the chunk and the scheduler stay float32.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F

from diffpour.common import batch_shard
from diffpour.model.common.action_representation import (
    STATE_KEY,
    check_action_representation,
    joint_dims_of,
    to_absolute,
    to_relative,
)
from diffpour.model.common.normalizer import LinearNormalizer
from diffpour.model.diffusion.conditional_unet1d import ConditionalUnet1D
from diffpour.model.vision.frame_cache import FrameFeatureCache
from diffpour.model.vision.multi_image_obs_encoder import MultiImageObsEncoder
from diffpour.policy.base_image_policy import BaseImagePolicy


def _fmt_shape(dims: Sequence) -> str:
    return "(" + ", ".join(str(d) for d in dims) + ")"


def execution_slice(n_obs_steps: int, n_action_steps: int, n_latency_steps: int = 0) -> slice:
    """The steps of a predicted (or training-window) chunk that are executed.

    A chunk's step ``n_obs_steps - 1`` is the current observation's step; execution starts
    ``n_latency_steps`` later and lasts ``n_action_steps``.
    """
    start = n_obs_steps - 1 + n_latency_steps
    return slice(start, start + n_action_steps)


def close_grippers(action: torch.Tensor, gripper_dims: slice, threshold: float) -> torch.Tensor:
    """Gripper commands above ``threshold`` set to 1.0 (fully closed); the rest unchanged.

    A gripper that is a position servo squeezes in proportion to how far its command lies
    past the contact, so a closing command the policy predicts a little short of 1 holds the
    container with less force than the demonstrations' 1.0 did.
    """
    grippers = action[..., gripper_dims]
    closed = torch.where(grippers > threshold, torch.ones_like(grippers), grippers)
    return torch.cat([action[..., : gripper_dims.start], closed,
                      action[..., gripper_dims.stop :]], dim=-1)


def _check_gripper_close(threshold: float | None, shape_meta: Mapping
                         ) -> tuple[float | None, slice | None]:
    """The threshold, and the action dims that are grippers (those after ``joint_dims``)."""
    if threshold is None:
        return None, None
    threshold = float(threshold)
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"policy: gripper_close_threshold must be in (0, 1), found {threshold}")
    dim = int(shape_meta["action"]["shape"][0])
    # the grippers follow the joints, so at least one dim must be left for them
    joint_dims = joint_dims_of(shape_meta, dim - 1, "policy: gripper_close_threshold")
    return threshold, slice(joint_dims, dim)


class DiffusionUnetHybridImagePolicy(BaseImagePolicy):
    def __init__(
        self,
        shape_meta: Mapping,
        noise_scheduler,
        obs_encoder: MultiImageObsEncoder,
        horizon: int,
        n_action_steps: int,
        n_obs_steps: int,
        n_latency_steps: int = 0,
        num_inference_steps: int | None = None,
        diffusion_step_embed_dim: int = 128,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
        action_representation: str = "absolute",
        cache_frames: bool = False,
        obs_noise: Mapping[str, float] | None = None,
        gripper_close_threshold: float | None = None,
    ):
        super().__init__()
        self.action_representation = action_representation
        self.relative_dims = check_action_representation(
            action_representation, shape_meta, "policy: "
        )
        action_shape = tuple(int(v) for v in shape_meta["action"]["shape"])
        if len(action_shape) != 1:
            raise ValueError(f"shape_meta action shape must be [Da], found {list(action_shape)}")
        if min(horizon, n_action_steps, n_obs_steps) < 1 or n_latency_steps < 0:
            raise ValueError(
                f"need horizon, n_action_steps, n_obs_steps >= 1 and n_latency_steps >= 0, "
                f"found {horizon}, {n_action_steps}, {n_obs_steps}, {n_latency_steps}"
            )
        needed = n_obs_steps - 1 + n_latency_steps + n_action_steps
        if needed > horizon:
            raise ValueError(
                f"horizon {horizon} is too short: n_obs_steps - 1 + n_latency_steps + "
                f"n_action_steps = {needed}"
            )
        self.obs_shapes = {
            key: tuple(int(v) for v in meta["shape"]) for key, meta in shape_meta["obs"].items()
        }
        self.rgb_keys = [k for k, m in shape_meta["obs"].items() if m.get("type") == "rgb"]
        self.obs_noise = self._check_obs_noise(obs_noise or {})
        self.action_dim = action_shape[0]
        self.gripper_close_threshold, self.gripper_dims = _check_gripper_close(
            gripper_close_threshold, shape_meta)
        self.horizon = horizon
        self.n_action_steps = n_action_steps
        self.n_obs_steps = n_obs_steps
        self.n_latency_steps = n_latency_steps

        self.obs_encoder = obs_encoder
        self.obs_feature_dim = int(obs_encoder.output_shape()[0])
        self.model = ConditionalUnet1D(
            input_dim=self.action_dim,
            global_cond_dim=self.obs_feature_dim * n_obs_steps,
            diffusion_step_embed_dim=diffusion_step_embed_dim,
            down_dims=down_dims,
            kernel_size=kernel_size,
            n_groups=n_groups,
            cond_predict_scale=cond_predict_scale,
        )
        self.normalizer = LinearNormalizer()
        self.noise_scheduler = noise_scheduler
        self.num_train_timesteps = int(noise_scheduler.config.num_train_timesteps)
        self.num_inference_steps = self._check_steps(num_inference_steps)
        self.last_timing: dict[str, float] = {}
        self.frame_cache = FrameFeatureCache() if cache_frames else None

    # ------------------------------------------------------------------ setup
    def _check_obs_noise(self, obs_noise: Mapping[str, float]) -> dict[str, float]:
        noise = {str(k): float(v) for k, v in obs_noise.items()}
        for key, std in noise.items():
            if key not in self.obs_shapes or key in self.rgb_keys:
                low_dim = [k for k in self.obs_shapes if k not in self.rgb_keys]
                raise ValueError(f"policy.obs_noise: '{key}' is not a low-dim observation of "
                                 f"this policy (low-dim keys: {low_dim})")
            if not std >= 0.0:
                raise ValueError(f"policy.obs_noise['{key}'] must be >= 0, found {std}")
        return noise

    def _check_steps(self, steps: int | None) -> int:
        steps = self.num_train_timesteps if steps is None else int(steps)
        if not 1 <= steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps must be in [1, {self.num_train_timesteps}], found {steps}"
            )
        return steps

    def set_normalizer(self, normalizer: LinearNormalizer) -> None:
        missing = [k for k in (*self.obs_shapes, "action") if k not in normalizer]
        if missing:
            raise ValueError(
                f"normalizer has no field for {missing}; fields: {sorted(normalizer.keys())}"
            )
        # A fresh copy: fields of an earlier normalizer must not linger.
        fresh = LinearNormalizer().to(self.device)
        fresh.load_state_dict(normalizer.state_dict())
        self.normalizer = fresh

    def _require_normalizer(self) -> None:
        if "action" not in self.normalizer:
            raise RuntimeError("the policy has no normalizer: call set_normalizer() first")

    # ------------------------------------------------------------------ validation
    def _select_obs(
        self, obs: Mapping[str, torch.Tensor], last: bool, where: str
    ) -> dict[str, torch.Tensor]:
        """Check every shape_meta key; keep ``n_obs_steps`` steps (the last or the first)."""
        if not isinstance(obs, Mapping):
            raise TypeError(f"{where} must be a dict of tensors, found {type(obs).__name__}")
        to = self.n_obs_steps
        batch = None
        selected = {}
        for key, shape in self.obs_shapes.items():
            expected = f"(B, >={to}, {', '.join(map(str, shape))})"
            if key not in obs:
                raise ValueError(f"{where} is missing key '{key}' (expected shape {expected})")
            x = obs[key]
            if not torch.is_tensor(x):
                raise TypeError(
                    f"{where}['{key}'] must be a torch.Tensor, found {type(x).__name__}"
                )
            bad = (
                x.ndim != 2 + len(shape)
                or tuple(x.shape[2:]) != shape
                or x.shape[1] < to
                or (batch is not None and x.shape[0] != batch)
            )
            if bad:
                if batch is not None:
                    expected = expected.replace("(B,", f"({batch},", 1)
                raise ValueError(
                    f"{where}['{key}']: expected shape {expected}, found {_fmt_shape(x.shape)}"
                )
            # uint8 camera bytes are welcome too: the normalizer maps them to [0, 1].
            if key in self.rgb_keys and not (x.is_floating_point() or x.dtype == torch.uint8):
                raise ValueError(
                    f"{where}['{key}']: rgb must be uint8 or float in [0, 1], found dtype "
                    f"{x.dtype}"
                )
            batch = x.shape[0]
            selected[key] = x[:, -to:] if last else x[:, :to]
        return selected

    def _check_action(self, action: torch.Tensor, batch: int) -> None:
        expected = (batch, self.horizon, self.action_dim)
        if not torch.is_tensor(action) or tuple(action.shape) != expected:
            found = _fmt_shape(action.shape) if torch.is_tensor(action) else type(action).__name__
            raise ValueError(
                f"batch['action']: expected shape {_fmt_shape(expected)}, found {found}"
            )

    # ------------------------------------------------------------------ building blocks
    def encode_obs(self, nobs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Normalised obs {key: (B, To, ...)} -> global condition (B, To * D)."""
        first = next(iter(nobs.values()))
        batch, steps = first.shape[:2]
        flat = {k: v.reshape(batch * steps, *v.shape[2:]) for k, v in nobs.items()}
        features = self.obs_encoder(flat)
        return features.reshape(batch, -1)

    def _add_obs_noise(self, nobs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Training only: Gaussian noise on the named low-dim inputs (normalised units, where
        [-1, 1] spans the training data), each step drawn apart. Noise on the joint state and
        its history hides the motion already under way, which in scripted demonstrations
        predicts the next targets so well that the policy otherwise learns to continue it and
        ignore where the containers are."""
        for key, std in self.obs_noise.items():
            if std > 0.0:
                x = nobs[key]
                nobs[key] = x + std * batch_shard.randn(x.shape, device=x.device).to(x.dtype)
        return nobs

    def _inference_cond(self, nobs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        # Random crops in training mode: every call encodes afresh.
        if self.frame_cache is None or self.training:
            return self.encode_obs(nobs)
        return self.frame_cache.global_cond(self.obs_encoder, nobs)

    def reset(self) -> None:
        """Forget the frames seen so far (the frame cache); call it between episodes."""
        if self.frame_cache is not None:
            self.frame_cache.clear()

    def conditional_sample(
        self,
        global_cond: torch.Tensor,
        generator: torch.Generator | None = None,
        num_inference_steps: int | None = None,
    ) -> torch.Tensor:
        """Denoise a Gaussian (B, horizon, Da) chunk given the global condition."""
        steps = self._check_steps(
            self.num_inference_steps if num_inference_steps is None else num_inference_steps
        )
        batch = global_cond.shape[0]
        shape = (batch, self.horizon, self.action_dim)
        noise_device = generator.device if generator is not None else global_cond.device
        trajectory = torch.randn(shape, generator=generator, device=noise_device)
        trajectory = trajectory.to(global_cond.device)
        scheduler = self.noise_scheduler
        scheduler.set_timesteps(steps)
        # The chunk and the scheduler stay float32; the UNet may hold bf16 weights.
        model_dtype = next(self.model.parameters()).dtype
        cache = self.model.prepare_condition(global_cond.to(model_dtype), batch)
        for t in scheduler.timesteps:
            # The step index on the UNet's device: no host copy inside a compiled CUDA graph.
            t_model = t.to(global_cond.device)
            model_output = self.model(trajectory.to(model_dtype), t_model, cond_cache=cache).float()
            trajectory = scheduler.step(
                model_output, t, trajectory, generator=generator
            ).prev_sample
        return trajectory

    # ------------------------------------------------------------------ API
    @torch.no_grad()
    def predict_action(
        self,
        obs_dict: Mapping[str, torch.Tensor],
        generator: torch.Generator | None = None,
        num_inference_steps: int | None = None,
    ) -> dict[str, torch.Tensor]:
        """obs {key: (B, >=To, ...)} -> {"action": (B, Ta, Da), "action_pred": (B, T, Da)}."""
        self._require_normalizer()
        t_start = self._clock()
        obs = self._select_obs(obs_dict, last=True, where="obs_dict")
        nobs = self.normalizer.normalize(obs)
        global_cond = self._inference_cond(nobs)
        t_encoded = self._clock()
        naction = self.conditional_sample(global_cond, generator, num_inference_steps)
        t_denoised = self._clock()
        action_pred = self.normalizer["action"].unnormalize(naction)
        if self.relative_dims:
            action_pred = to_absolute(action_pred, obs[STATE_KEY][:, -1], self.relative_dims)
        if self.gripper_close_threshold is not None:
            action_pred = close_grippers(action_pred, self.gripper_dims,
                                         self.gripper_close_threshold)
        steps = execution_slice(self.n_obs_steps, self.n_action_steps, self.n_latency_steps)
        action = action_pred[:, steps]
        self.last_timing = {
            "encoder_s": t_encoded - t_start,
            "denoise_s": t_denoised - t_encoded,
            "total_s": self._clock() - t_start,
        }
        return {"action": action, "action_pred": action_pred}

    def _clock(self) -> float:
        # Wall clock for ``last_timing``; CUDA work is asynchronous, so wait for it first.
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def compute_loss(self, batch: Mapping) -> torch.Tensor:
        """Diffusion loss of ``batch = {"obs": {key: (B, >=To, ...)}, "action": (B, T, Da)}``.

        An optional ``batch["loss_mask"]`` ((B, T) or (B, T, Da), bool or weights) restricts
        the loss to the marked actions (mean over the marked elements).
        """
        self._require_normalizer()
        if "obs" not in batch or "action" not in batch:
            raise ValueError(f"batch needs keys 'obs' and 'action', found {sorted(batch)}")
        obs = self._select_obs(batch["obs"], last=False, where="batch['obs']")
        bsz = next(iter(obs.values())).shape[0]
        self._check_action(batch["action"], bsz)
        nobs = self._add_obs_noise(self.normalizer.normalize(obs))
        action = batch["action"]
        if self.relative_dims:
            action = to_relative(action, obs[STATE_KEY][:, -1], self.relative_dims)
        trajectory = self.normalizer["action"].normalize(action)
        global_cond = self.encode_obs(nobs)

        # batch_shard: a data-parallel rank draws for its rows of the global batch.
        noise = batch_shard.randn(trajectory.shape, device=trajectory.device)
        timesteps = batch_shard.randint(
            0, self.num_train_timesteps, (bsz,), device=trajectory.device, dtype=torch.long
        )
        noisy = self.noise_scheduler.add_noise(trajectory, noise, timesteps)
        pred = self.model(noisy, timesteps, global_cond)

        prediction_type = self.noise_scheduler.config.prediction_type
        if prediction_type == "epsilon":
            target = noise
        elif prediction_type == "sample":
            target = trajectory
        elif prediction_type == "v_prediction":
            target = self.noise_scheduler.get_velocity(trajectory, noise, timesteps)
        else:
            raise ValueError(f"unsupported prediction_type {prediction_type!r}")
        loss = F.mse_loss(pred.float(), target.float(), reduction="none")
        mask = batch.get("loss_mask")
        if mask is None:
            return loss.mean()
        mask = mask.to(loss.device, loss.dtype)
        if mask.shape == loss.shape[:2]:
            mask = mask.unsqueeze(-1)
        if mask.shape not in (loss.shape, (*loss.shape[:2], 1)):
            raise ValueError(
                f"batch['loss_mask']: expected shape {_fmt_shape(loss.shape[:2])} or "
                f"{_fmt_shape(loss.shape)}, found {_fmt_shape(batch['loss_mask'].shape)}"
            )
        mask = mask.expand_as(loss)
        return (loss * mask).sum() / mask.sum().clamp_min(1.0)
