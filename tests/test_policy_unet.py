"""ConditionalUnet1D: the thesis configuration's size and shapes, FiLM, cached condition."""

import math

import pytest
import torch

from diffpour.model.diffusion.conditional_unet1d import ConditionalUnet1D
from diffpour.model.diffusion.positional_embedding import SinusoidalPosEmb

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def thesis_unet() -> ConditionalUnet1D:
    return ConditionalUnet1D(
        input_dim=16,
        global_cond_dim=666,
        diffusion_step_embed_dim=128,
        down_dims=[256, 512, 1024],
        kernel_size=5,
        n_groups=8,
        cond_predict_scale=True,
    )


def test_thesis_unet_has_the_original_parameter_count_and_output_shape():
    torch.manual_seed(0)
    unet = thesis_unet().eval()
    assert sum(p.numel() for p in unet.parameters()) == 72_553_872
    sample, cond = torch.randn(2, 8, 16), torch.randn(2, 666)
    with torch.no_grad():
        out = unet(sample, torch.tensor([3, 97]), cond)
        assert out.shape == (2, 8, 16) and torch.isfinite(out).all()
        # The per-step cache of the global-condition projections gives the same result.
        cache = unet.prepare_condition(cond, batch_size=2)
        torch.testing.assert_close(
            unet(sample, torch.tensor([3, 97]), cond_cache=cache), out, rtol=1e-4, atol=1e-5
        )
        # The condition and the step both change the prediction (FiLM is wired in).
        assert not torch.allclose(unet(sample, torch.tensor([3, 97]), cond + 1.0), out)
        assert not torch.allclose(unet(sample, 50, cond), out)


def test_small_unet_shapes_timesteps_and_film_variants():
    for predict_scale in (True, False):
        unet = ConditionalUnet1D(
            7,
            12,
            diffusion_step_embed_dim=16,
            down_dims=(32, 64),
            kernel_size=3,
            n_groups=8,
            cond_predict_scale=predict_scale,
        )
        film = unet.down_modules[0][0].cond_encoder[1]
        assert film.out_features == (64 if predict_scale else 32)
        sample, cond = torch.randn(3, 4, 7), torch.randn(3, 12)
        with torch.no_grad():
            by_int = unet(sample, 5, cond)
            torch.testing.assert_close(unet(sample, torch.tensor(5), cond), by_int)
            torch.testing.assert_close(unet(sample, torch.full((3,), 5), cond), by_int)
        assert by_int.shape == (3, 4, 7)
    unconditional = ConditionalUnet1D(7, None, diffusion_step_embed_dim=16, down_dims=(32,))
    assert unconditional(torch.randn(2, 5, 7), 1).shape == (2, 5, 7)


def test_unet_refuses_bad_inputs():
    unet = ConditionalUnet1D(
        7, 12, diffusion_step_embed_dim=16, down_dims=(32, 64, 128), kernel_size=3
    )
    with pytest.raises(ValueError, match="T=6 must be divisible by 4"):
        unet(torch.randn(1, 6, 7), 1, torch.randn(1, 12))
    with pytest.raises(ValueError, match=r"global_cond must have shape \(1, 12\), found \(1, 11\)"):
        unet(torch.randn(1, 8, 7), 1, torch.randn(1, 11))
    with pytest.raises(ValueError, match=r"sample must have shape \(B, T, 7\)"):
        unet(torch.randn(1, 8, 6), 1, torch.randn(1, 12))


def test_sinusoidal_embedding_values():
    emb = SinusoidalPosEmb(8)(torch.tensor([0.0, 2.0]))
    assert emb.shape == (2, 8)
    torch.testing.assert_close(emb[0], torch.tensor([0.0] * 4 + [1.0] * 4))
    freqs = torch.tensor([10000 ** (-i / 3) for i in range(4)])
    torch.testing.assert_close(emb[1, :4], torch.sin(2.0 * freqs))
    torch.testing.assert_close(emb[1, 4:], torch.cos(2.0 * freqs))
    assert math.isclose(freqs[-1].item(), 1e-4, rel_tol=1e-5)
