"""AttnUnet1D and the diffusion-step embedding: paper-size counts, shapes, conditioning, init."""

from __future__ import annotations

import math

import pytest
import torch
from diffusers.models.embeddings import get_timestep_embedding

from cage.nn.embeddings import DiffusionStepEmbedding, timestep_embedding
from cage.nn.unet1d import AttnUnet1D, ConditionalUnet1D

SMALL = dict(input_dim=10, cond_dim=16, down_dims=(16, 32, 64), num_groups=4, num_heads=2, step_embed_dim=16)


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_paper_configuration_counts_per_group():
    with torch.device("meta"):
        unet = AttnUnet1D()
    groups = {name: count(child) for name, child in unet.named_children()}
    assert groups == {
        "step_embedding": 2_099_712,
        "cond_norm": 1_024,
        "conv_in": 7_936,
        "down_blocks": 33_282_304,
        "mid_block": 34_636_800,
        "up_blocks": 18_521_856,
        "conv_out": 8_202,
    }
    assert count(unet) == 88_557_834
    # Attention everywhere but the bottleneck levels; no resampling at the bottom and at the output.
    assert [len(level.attentions) for level in unet.down_blocks] == [2, 2, 0]
    assert [len(level.attentions) for level in unet.up_blocks] == [0, 2, 2]
    assert isinstance(unet.down_blocks[-1].resample, torch.nn.Identity)
    assert isinstance(unet.up_blocks[-1].resample, torch.nn.Identity)


@pytest.mark.parametrize("length", [24, 22, 21, 1])
def test_output_shape_for_any_length(length: int):
    torch.manual_seed(0)
    unet = AttnUnet1D(**SMALL)
    out = unet(torch.randn(2, length, 10), torch.tensor([3, 70]), torch.randn(2, 4, 16))
    assert out.shape == (2, length, 10)
    assert torch.isfinite(out).all()


def test_timestep_forms_agree():
    torch.manual_seed(0)
    unet = AttnUnet1D(**SMALL).eval()
    sample, cond = torch.randn(2, 24, 10), torch.randn(2, 4, 16)
    reference = unet(sample, torch.tensor([5, 5]), cond)
    for timestep in (5, 5.0, torch.tensor(5), torch.tensor([5.0, 5.0])):
        torch.testing.assert_close(unet(sample, timestep, cond), reference)
    assert not torch.allclose(unet(sample, 6, cond), reference)


def test_condition_tokens_and_gradients_reach_every_parameter():
    torch.manual_seed(0)
    unet = AttnUnet1D(**SMALL)
    sample, cond = torch.randn(2, 24, 10), torch.randn(2, 4, 16)
    out = unet(sample, torch.tensor([1, 2]), cond)
    assert not torch.allclose(out, unet(sample, torch.tensor([1, 2]), cond + 1.0))
    out.square().mean().backward()
    missing = [name for name, p in unet.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


def test_init_truncated_normal_zero_bias_and_depth_rescaling():
    torch.manual_seed(0)
    unet = AttnUnet1D(input_dim=10, cond_dim=64, down_dims=(64, 128, 256))
    layers = [
        m
        for m in unet.modules()
        if isinstance(m, (torch.nn.Linear, torch.nn.Conv1d, torch.nn.ConvTranspose1d))
    ]
    assert all(m.bias.abs().max() == 0 for m in layers if m.bias is not None)

    def std(weight: torch.Tensor) -> float:
        return weight.detach().std().item()

    # Not rescaled: outside the levels.
    assert std(unet.step_embedding.linear_in.weight) == pytest.approx(0.02, rel=0.05)
    assert std(unet.conv_in.weight) == pytest.approx(0.02, rel=0.05)
    # Down levels 1..3, mid 4, up levels 3..1 (the last one, nearest the output, is 1).
    expected = {
        unet.down_blocks[0].resnets[0].conv1: 1,
        unet.down_blocks[1].attentions[0].ff.proj_in: 2,
        unet.down_blocks[2].resnets[1].conv2: 3,
        unet.mid_block.resnets[0].conv1: 4,
        unet.up_blocks[0].resnets[0].conv1: 3,
        unet.up_blocks[1].resample: 2,
        unet.up_blocks[2].attentions[1].cross_attn.to_k: 1,
    }
    for module, depth in expected.items():
        assert std(module.weight) == pytest.approx(0.02 / math.sqrt(2 * depth), rel=0.05)


def test_bad_arguments_raise_with_the_value():
    with pytest.raises(ValueError, match="kernel_size=4"):
        AttnUnet1D(kernel_size=4)
    with pytest.raises(ValueError, match=r"down_dims=\(\)"):
        AttnUnet1D(down_dims=())
    with pytest.raises(ValueError, match=r"down_dims=\(250, 500\)"):
        AttnUnet1D(down_dims=(250, 500))
    with pytest.raises(ValueError, match="layers_per_block=0"):
        AttnUnet1D(layers_per_block=0)
    with pytest.raises(ValueError, match="dropout=1.5"):
        AttnUnet1D(dropout=1.5)
    unet = AttnUnet1D(**SMALL)
    with pytest.raises(ValueError, match=r"\(3,\)"):
        unet(torch.randn(2, 24, 10), torch.tensor([1, 2, 3]), torch.randn(2, 4, 16))


@pytest.mark.parametrize(
    "dim, flip, shift, max_period", [(512, False, 1.0, 10000), (64, True, 0.0, 10000), (33, False, 1.0, 500)]
)
def test_timestep_embedding_equals_diffusers(dim: int, flip: bool, shift: float, max_period: float):
    timesteps = torch.tensor([0, 1, 7, 99, 250])
    expected = get_timestep_embedding(
        timesteps, dim, flip_sin_to_cos=flip, downscale_freq_shift=shift, max_period=max_period
    )
    actual = timestep_embedding(
        timesteps, dim, flip_sin_to_cos=flip, downscale_freq_shift=shift, max_period=max_period
    )
    torch.testing.assert_close(actual, expected, atol=0, rtol=0)
    fractional = timesteps.float() + 0.5
    torch.testing.assert_close(timestep_embedding(fractional, dim), get_timestep_embedding(fractional, dim))


def test_diffusion_step_embedding_shape_and_count():
    embedding = DiffusionStepEmbedding()
    assert count(embedding) == 2_099_712
    assert embedding(torch.tensor([0, 50])).shape == (2, 512)


# ---------------------------------------------------------------------------------- ConditionalUnet1D (DP)

FILM_SMALL = dict(input_dim=10, global_cond_dim=12, down_dims=(16, 32, 64), num_groups=4, step_embed_dim=8)


def test_conditional_unet_at_the_dp_baseline_configuration_has_the_official_count():
    with torch.device("meta"):
        unet = ConditionalUnet1D(global_cond_dim=2 * 2 * 512, down_dims=(256, 512, 1024), kernel_size=5)
    assert count(unet) == 92_355_466  # REFERENCE.md section 4
    assert count(unet.step_embedding) == 128 * 512 + 512 + 512 * 128 + 128
    assert isinstance(unet.step_embedding.act, torch.nn.Mish)
    # DP's layout: the first level reads the raw actions; n - 1 up levels, each upsampling.
    assert unet.down_blocks[0].resnets[0].block1[0].in_channels == 10
    assert len(unet.up_blocks) == 2
    assert all(isinstance(level.resample, torch.nn.ConvTranspose1d) for level in unet.up_blocks)
    assert isinstance(unet.down_blocks[-1].resample, torch.nn.Identity)
    assert all(len(level.attentions) == 0 for level in (*unet.down_blocks, unet.mid_block, *unet.up_blocks))


@pytest.mark.parametrize("length", [16, 15, 1])
def test_conditional_unet_shapes_and_token_or_flat_condition(length: int):
    torch.manual_seed(0)
    unet = ConditionalUnet1D(**FILM_SMALL).eval()
    sample, tokens = torch.randn(2, length, 10), torch.randn(2, 3, 4)
    out = unet(sample, torch.tensor([3, 70]), tokens)
    assert out.shape == (2, length, 10) and torch.isfinite(out).all()
    torch.testing.assert_close(unet(sample, torch.tensor([3, 70]), tokens.flatten(1)), out)


def test_conditional_unet_film_reads_step_and_condition_and_every_parameter_trains():
    torch.manual_seed(0)
    unet = ConditionalUnet1D(**FILM_SMALL)
    sample, cond = torch.randn(2, 16, 10), torch.randn(2, 12)
    out = unet(sample, torch.tensor([1, 2]), cond)
    assert not torch.allclose(out, unet(sample, torch.tensor([1, 2]), cond + 1.0))
    assert not torch.allclose(out, unet(sample, torch.tensor([5, 6]), cond))
    out.square().mean().backward()
    missing = [name for name, p in unet.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


def test_conditional_unet_shift_only_film_and_bad_arguments():
    shift_only = ConditionalUnet1D(**FILM_SMALL, film_scale=False)
    assert shift_only.down_blocks[0].resnets[0].film[1].out_features == 16  # shift only, no scale
    assert shift_only(torch.randn(1, 8, 10), 3, torch.randn(1, 12)).shape == (1, 8, 10)
    with pytest.raises(ValueError, match="expected self.global_cond_dim=12"):
        shift_only(torch.randn(1, 8, 10), 3, torch.randn(1, 13))
    with pytest.raises(ValueError, match="kernel_size=4"):
        ConditionalUnet1D(kernel_size=4)
    with pytest.raises(ValueError, match="global_cond_dim=0"):
        ConditionalUnet1D(global_cond_dim=0)


def test_a_fixed_condition_gives_the_same_noise_and_projects_each_key_value_once():
    """One prediction's DDIM loop: the keys and values of the condition, all computed before the first step,
    serve every step, with the outputs of the unfixed condition."""
    torch.manual_seed(0)
    unet = AttnUnet1D(**SMALL).eval()
    cond = torch.randn(2, 3, 16)
    calls = []
    hooks = [
        m.cross_attn.to_k.register_forward_hook(lambda *_: calls.append(1))
        for m in unet.modules()
        if getattr(m, "cross_attn", None) is not None
    ]
    fixed = unet.fix_condition(cond)
    assert hooks and len(calls) == len(hooks)  # every cross-attention's, before the loop
    for step in (90, 50, 10):
        sample = torch.randn(2, 20, 10)
        assert torch.allclose(unet(sample, step, fixed), unet(sample, step, cond), atol=1e-6)
    for hook in hooks:
        hook.remove()
    # Unfixed: every cross-attention projects at each of the 3 steps; fixed: no more.
    assert len(calls) == 4 * len(hooks)


@pytest.mark.parametrize("film_scale", [True, False])
def test_a_fixed_film_condition_gives_the_same_noise_and_projects_the_condition_once(film_scale: bool):
    """DP's FiLM UNet in one prediction's DDIM loop: each FiLM layer's projection of the observation
    features, computed before the first step, serves every step (only the step embedding is projected
    there), with the outputs of the unfixed condition, for tokens or a flat condition."""
    from cage.nn.unet_blocks import ConditionalResidualBlock1D

    torch.manual_seed(0)
    unet = ConditionalUnet1D(global_cond_dim=24, down_dims=(16, 32), num_groups=4, step_embed_dim=8,
                             film_scale=film_scale).eval()  # fmt: skip
    blocks = [m for m in unet.modules() if isinstance(m, ConditionalResidualBlock1D)]
    with torch.no_grad():  # a distinct projection per block and bias: a mix-up would show
        for block in blocks:
            block.film[1].bias.normal_()
    tokens = torch.randn(2, 3, 8)
    calls = []
    hooks = [block.film[1].register_forward_hook(lambda *_: calls.append(1)) for block in blocks]
    fixed = unet.fix_condition(tokens)
    assert fixed.shape == (2, 24) and not calls  # the whole FiLM Linear is not run when fixed
    for step in (90, 50, 10):
        sample, before = torch.randn(2, 16, 10), len(calls)
        fixed_noise = unet(sample, step, fixed)
        assert len(calls) == before
        torch.testing.assert_close(fixed_noise, unet(sample, step, tokens), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(fixed_noise, unet(sample, step, tokens.flatten(1)), rtol=1e-5, atol=1e-5)
    for hook in hooks:
        hook.remove()
    assert len(calls) == 2 * 3 * len(blocks)  # unfixed: every block's FiLM at every step
    with pytest.raises(ValueError, match="expected self.global_cond_dim=24"):
        unet.fix_condition(torch.randn(2, 25))
