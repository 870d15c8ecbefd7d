"""FiLM-conditioned temporal UNet that predicts the noise (or sample) of an action chunk.

The architecture follows the CNN-based Diffusion Policy (Chi et al., 2023): residual blocks of
two ``Conv1dBlock`` whose first output is modulated per channel by a scale and bias predicted
from the condition (diffusion-step embedding concatenated with the global observation
feature); strided-conv downsampling, transposed-conv upsampling and skip connections between
matching resolutions. Module names mirror the original implementation so its checkpoints'
state-dict keys line up.

Inference speed-up: the condition is ``[step_embedding, global_cond]`` and only the first
part changes between denoising steps, so ``prepare_condition`` projects ``global_cond``
through every FiLM layer once (``FiLMCache``) and each step adds the small step-dependent
term. This gives the same result as the plain forward pass up to float rounding.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from diffpour.model.diffusion.conv1d_components import Conv1dBlock, Downsample1d, Upsample1d
from diffpour.model.diffusion.positional_embedding import SinusoidalPosEmb


@dataclass
class _BlockFiLM:
    """Per residual block: step-part of the FiLM weight and the cached global-cond term."""

    step_weight: torch.Tensor  # (film_channels, step_dim), contiguous
    global_term: torch.Tensor  # (B, film_channels): W_global @ mish(global_cond) + bias


@dataclass
class FiLMCache:
    """The global-condition part of every FiLM projection, valid for fixed weights."""

    blocks: list[_BlockFiLM]
    batch_size: int


class ConditionalResidualBlock1D(nn.Module):
    """Two ``Conv1dBlock``; FiLM (``scale * x + bias``, or ``x + bias``) between them."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        cond_dim: int,
        kernel_size: int = 3,
        n_groups: int = 8,
        cond_predict_scale: bool = False,
    ):
        super().__init__()
        self.out_channels = out_channels
        self.cond_predict_scale = cond_predict_scale
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(in_channels, out_channels, kernel_size, n_groups),
                Conv1dBlock(out_channels, out_channels, kernel_size, n_groups),
            ]
        )
        film_channels = 2 * out_channels if cond_predict_scale else out_channels
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, film_channels))
        self.residual_conv = (
            nn.Conv1d(in_channels, out_channels, 1)
            if in_channels != out_channels
            else nn.Identity()
        )

    @property
    def film_linear(self) -> nn.Linear:
        return self.cond_encoder[1]

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """``x`` (B, in, T); ``film`` (B, film_channels) = ``cond_encoder(cond)``."""
        out = self.blocks[0](x)
        film = film.unsqueeze(-1)
        if self.cond_predict_scale:
            scale, bias = film[:, : self.out_channels], film[:, self.out_channels :]
            out = scale * out + bias
        else:
            out = out + film
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


def _refuse_local_cond(name: str, value) -> None:
    if value is not None:
        raise ValueError(
            f"ConditionalUnet1D: {name} must be None, this network has no local (per-step) "
            "conditioning; pass the observation features as global_cond"
        )


class ConditionalUnet1D(nn.Module):
    """Denoiser ``(sample (B, T, C), timestep, global_cond (B, G)) -> (B, T, C)``.

    ``T`` must be divisible by ``2 ** (len(down_dims) - 1)`` (the skip connections join
    feature maps of equal length). With ``input_dim=16, global_cond_dim=666,
    down_dims=(256, 512, 1024), kernel_size=5, n_groups=8, diffusion_step_embed_dim=128,
    cond_predict_scale=True`` the network has 72,553,872 parameters, like the original.

    There is no local (per-step) conditioning: ``local_cond_dim`` and ``local_cond`` exist so
    that code written for diffusion_policy's ``ConditionalUnet1D`` runs unchanged when it
    passes ``None``, and are refused otherwise.
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int | None,
        diffusion_step_embed_dim: int = 128,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
        local_cond_dim: int | None = None,
    ):
        super().__init__()
        _refuse_local_cond("local_cond_dim", local_cond_dim)
        down_dims = [int(d) for d in down_dims]
        if not down_dims:
            raise ValueError("ConditionalUnet1D: down_dims must name at least one level")
        self.input_dim = input_dim
        self.global_cond_dim = int(global_cond_dim or 0)
        self.step_embed_dim = diffusion_step_embed_dim
        self.n_levels = len(down_dims)

        dsed = diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed),
            nn.Linear(dsed, dsed * 4),
            nn.Mish(),
            nn.Linear(dsed * 4, dsed),
        )
        cond_dim = dsed + self.global_cond_dim

        def block(c_in: int, c_out: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(
                c_in, c_out, cond_dim, kernel_size, n_groups, cond_predict_scale
            )

        all_dims = [input_dim, *down_dims]
        level_io = list(zip(all_dims[:-1], all_dims[1:], strict=True))

        self.down_modules = nn.ModuleList()
        for level, (c_in, c_out) in enumerate(level_io):
            is_last = level == len(level_io) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [
                        block(c_in, c_out),
                        block(c_out, c_out),
                        nn.Identity() if is_last else Downsample1d(c_out),
                    ]
                )
            )

        mid_dim = all_dims[-1]
        self.mid_modules = nn.ModuleList([block(mid_dim, mid_dim), block(mid_dim, mid_dim)])

        # Decoder levels mirror the encoder minus its first (input) level; each takes the
        # concatenation of the upsampled features and the matching skip connection.
        self.up_modules = nn.ModuleList()
        for c_in, c_out in reversed(level_io[1:]):
            self.up_modules.append(
                nn.ModuleList([block(c_out * 2, c_in), block(c_in, c_in), Upsample1d(c_in)])
            )

        start_dim = down_dims[0]
        self.final_conv = nn.Sequential(
            Conv1dBlock(start_dim, start_dim, kernel_size, n_groups),
            nn.Conv1d(start_dim, input_dim, 1),
        )

    # ------------------------------------------------------------------ helpers
    def residual_blocks(self) -> list[ConditionalResidualBlock1D]:
        """Every FiLM block in forward order (the order ``FiLMCache.blocks`` uses)."""
        blocks: list[ConditionalResidualBlock1D] = []
        for level in self.down_modules:
            blocks += [level[0], level[1]]
        blocks += list(self.mid_modules)
        for level in self.up_modules:
            blocks += [level[0], level[1]]
        return blocks

    def _timesteps(self, timestep, batch_size: int, device: torch.device) -> torch.Tensor:
        t = torch.as_tensor(timestep, device=device)
        if t.ndim == 0:
            t = t[None]
        if t.ndim != 1 or t.shape[0] not in (1, batch_size):
            raise ValueError(
                f"timestep must be a scalar or shape ({batch_size},), found {tuple(t.shape)}"
            )
        return t.expand(batch_size)

    def embed_timestep(self, timestep, batch_size: int, device: torch.device) -> torch.Tensor:
        sinusoid = self.diffusion_step_encoder[0](self._timesteps(timestep, batch_size, device))
        # The sinusoid is computed in float32; the MLP runs in the weights' dtype.
        mlp = self.diffusion_step_encoder[1:]
        return mlp(sinusoid.to(self.diffusion_step_encoder[1].weight.dtype))

    def _check_sample(self, sample: torch.Tensor) -> None:
        if sample.ndim != 3 or sample.shape[-1] != self.input_dim:
            raise ValueError(
                f"sample must have shape (B, T, {self.input_dim}), found {tuple(sample.shape)}"
            )
        factor = 2 ** (self.n_levels - 1)
        if sample.shape[1] % factor:
            raise ValueError(
                f"sample length T={sample.shape[1]} must be divisible by {factor} "
                f"(2 ** (len(down_dims) - 1))"
            )

    def _check_global_cond(self, global_cond: torch.Tensor | None, batch_size: int) -> None:
        if self.global_cond_dim == 0:
            if global_cond is not None:
                raise ValueError("this UNet was built without global conditioning")
            return
        if global_cond is None or tuple(global_cond.shape) != (batch_size, self.global_cond_dim):
            found = None if global_cond is None else tuple(global_cond.shape)
            raise ValueError(
                f"global_cond must have shape ({batch_size}, {self.global_cond_dim}), found {found}"
            )

    @torch.no_grad()
    def prepare_condition(self, global_cond: torch.Tensor | None, batch_size: int) -> FiLMCache:
        """Project ``global_cond`` through every FiLM layer once (for repeated denoising)."""
        self._check_global_cond(global_cond, batch_size)
        split = self.step_embed_dim
        blocks = []
        for res_block in self.residual_blocks():
            linear = res_block.film_linear
            if global_cond is None:
                term = linear.bias.expand(batch_size, -1)
            else:
                term = F.linear(F.mish(global_cond), linear.weight[:, split:], linear.bias)
            blocks.append(_BlockFiLM(linear.weight[:, :split].contiguous(), term))
        return FiLMCache(blocks, batch_size)

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor | int | float,
        global_cond: torch.Tensor | None = None,
        cond_cache: FiLMCache | None = None,
        local_cond: None = None,
    ) -> torch.Tensor:
        """Predict for ``sample`` (B, T, input_dim) at diffusion ``timestep``.

        Pass either ``global_cond`` (B, global_cond_dim) or a ``cond_cache`` made by
        ``prepare_condition`` from it (faster when the same condition is denoised repeatedly).
        ``local_cond`` mirrors diffusion_policy's argument and must be None (the third
        positional argument here is ``global_cond``; diffusion_policy's is ``local_cond``).
        """
        _refuse_local_cond("local_cond", local_cond)
        self._check_sample(sample)
        batch_size = sample.shape[0]
        step_feature = self.embed_timestep(timestep, batch_size, sample.device).to(sample.dtype)

        blocks = self.residual_blocks()
        if cond_cache is not None:
            if cond_cache.batch_size != batch_size:
                raise ValueError(
                    f"cond_cache was prepared for batch {cond_cache.batch_size}, "
                    f"sample has batch {batch_size}"
                )
            step_act = F.mish(step_feature)
            films = [c.global_term + F.linear(step_act, c.step_weight) for c in cond_cache.blocks]
        else:
            self._check_global_cond(global_cond, batch_size)
            cond = (
                step_feature if global_cond is None else torch.cat([step_feature, global_cond], -1)
            )
            films = [b.cond_encoder(cond) for b in blocks]
        film_of = dict(zip(map(id, blocks), films, strict=True))

        x = sample.transpose(1, 2)  # (B, C, T): channels for Conv1d
        skips = []
        for res1, res2, downsample in self.down_modules:
            x = res2(res1(x, film_of[id(res1)]), film_of[id(res2)])
            skips.append(x)
            x = downsample(x)
        for res in self.mid_modules:
            x = res(x, film_of[id(res)])
        for res1, res2, upsample in self.up_modules:
            x = torch.cat((x, skips.pop()), dim=1)
            x = res2(res1(x, film_of[id(res1)]), film_of[id(res2)])
            x = upsample(x)
        x = self.final_conv(x)
        return x.transpose(1, 2)
