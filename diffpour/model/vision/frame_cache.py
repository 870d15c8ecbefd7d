"""Image features of the frames of the last call, reused for the frames that come back.

At inference the policy sees the last ``n_obs_steps`` frames of every camera; from one call
to the next (a robot asking once per control step, as the policy server does) all but the
newest are frames that were encoded already. ``FrameFeatureCache`` keeps, per batch row,
the frames of the previous call and their image features, and runs the image encoders only
on frames it has not seen. A frame counts as seen only when it is bit-identical to one of
the row's cached frames and the encoder's weights, mode and autocast state are those the
features were computed with, so the condition is the one a full encoding gives (up to the
float rounding of a different batch size). ``clear()`` (the policy's ``reset()``) forgets
everything, e.g. between episodes.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping

import torch

from diffpour.model.vision.multi_image_obs_encoder import MultiImageObsEncoder


def _encoder_state(encoder: MultiImageObsEncoder, device: torch.device) -> tuple:
    """What the cached features depend on besides the frames. In-place updates (optimizer,
    EMA, load_state_dict) bump a tensor's version; moving it changes its storage."""
    tensors = itertools.chain(encoder.parameters(), encoder.buffers())
    return (
        encoder.training,
        torch.is_autocast_enabled(device.type),
        torch.get_autocast_dtype(device.type),
        tuple((t.data_ptr(), t._version) for t in tensors),
    )


class FrameFeatureCache:
    def __init__(self):
        self.clear()

    def clear(self) -> None:
        self._frames: dict[str, torch.Tensor] | None = None  # {key: (B, To, 3, H, W)}
        self._features: dict[str, torch.Tensor] | None = None  # {key: (B, To, F)}
        self._state: tuple | None = None
        # Frame steps (all cameras of one row and step) encoded / reused by the last call.
        self.last_encoded = 0
        self.last_reused = 0

    def global_cond(
        self, encoder: MultiImageObsEncoder, nobs: Mapping[str, torch.Tensor]
    ) -> torch.Tensor:
        """Normalised obs {key: (B, To, ...)} -> (B, To * D), as the policy's encode_obs."""
        batch, steps = next(iter(nobs.values())).shape[:2]
        flat = {k: v.reshape(batch * steps, *v.shape[2:]) for k, v in nobs.items()}
        if not encoder.rgb_keys:
            return encoder(flat).reshape(batch, -1)
        features = self._rgb_features(encoder, {k: nobs[k] for k in encoder.rgb_keys})
        flat_rgb = {k: v.reshape(batch * steps, -1) for k, v in features.items()}
        return encoder.combine(flat_rgb, flat).reshape(batch, -1)

    def _match(self, images: Mapping[str, torch.Tensor], state: tuple) -> torch.Tensor:
        """(B, To) index of the cached step that holds the same frames (every camera), or -1."""
        first = next(iter(images.values()))
        batch, steps = first.shape[:2]
        none = torch.full((batch, steps), -1, dtype=torch.long)
        old = self._frames
        if old is None or state != self._state or any(
            old[k].shape != v.shape or old[k].dtype != v.dtype or old[k].device != v.device
            for k, v in images.items()
        ):
            return none
        same = torch.ones(batch, steps, steps, dtype=torch.bool, device=first.device)
        for key, new in images.items():
            new, cached = new.flatten(2), old[key].flatten(2)
            for j, s in itertools.product(range(steps), repeat=2):
                same[:, j, s] &= (new[:, j] == cached[:, s]).all(-1)
        same = same.cpu()  # one host sync for the whole comparison
        return torch.where(same.any(-1), same.to(torch.uint8).argmax(-1), none)

    def _rgb_features(
        self, encoder: MultiImageObsEncoder, images: Mapping[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        device = next(iter(images.values())).device
        state = _encoder_state(encoder, device)
        source = self._match(images, state)
        hit = source >= 0
        hit_b, hit_j = hit.nonzero(as_tuple=True)
        miss_b, miss_j = (~hit).nonzero(as_tuple=True)
        encoded = {}
        if len(miss_b):
            encoded = encoder.encode_rgb({k: v[miss_b, miss_j] for k, v in images.items()})
        features = {}
        for key, frames in images.items():
            parts = [encoded[key]] if len(miss_b) else []
            if len(hit_b):
                parts.append(self._features[key][hit_b, source[hit_b, hit_j]])
            rows = torch.cat([miss_b, hit_b]) * frames.shape[1] + torch.cat([miss_j, hit_j])
            stacked = torch.cat(parts)
            out = stacked.new_empty(frames.shape[0] * frames.shape[1], stacked.shape[-1])
            out[rows.to(out.device)] = stacked
            features[key] = out.reshape(*frames.shape[:2], -1)
        self._frames, self._features, self._state = dict(images), features, state
        self.last_encoded, self.last_reused = len(miss_b), len(hit_b)
        return features
