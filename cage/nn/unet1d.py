"""The noise predictors: CAGE's Attn-UNet and Diffusion Policy's FiLM ConditionalUnet1D.

- `AttnUnet1D` (paper, Sec. "Diffusion Action Head with Attention"): the diffusion step k conditions every
  ResNet block through FiLM; the observation tokens condition the network only through cross-attention.
  Structure, widths and initialization follow the official code (`model/diffusion/conditional_unet1d.py:
  ConditionalAttnUnet1D`, `model/diffusion/blocks.py`): 88,557,834 parameters at the paper configuration.
- `ConditionalUnet1D` (Chi et al., Diffusion Policy, `model/diffusion/conditional_unet1d.py`): the step
  embedding concatenated with the flattened observation condition drives FiLM in every block; no
  attention. 92,355,466 parameters at the configuration of CAGE's DP baseline (global condition 2048).

Both are built from the levels of `cage.nn.unet_blocks` and take ``(sample, timestep, cond)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from einops import rearrange
from torch import nn

from cage.nn.attention import FixedCondition, TransformerBlock
from cage.nn.conv import Conv1d
from cage.nn.embeddings import DiffusionStepEmbedding
from cage.nn.unet_blocks import (
    ConditionalResidualBlock1D,
    Conv1dBlock,
    FilmAtStep,
    MidBlock1D,
    ResNetBlock1D,
    UNetLevel1D,
    batch_timesteps,
    check_unet_arguments,
    pad_length,
)


class AttnUnet1D(nn.Module):
    """1-D UNet over the action sequence with FiLM for the diffusion step and cross-attention for tokens.

    Levels 0..n-2 of the down path have attention and halve the length; the last level has neither.
    The up path mirrors it: its first level (the bottleneck width) has no attention, the others do,
    and every level but the last doubles the length. Each down level's output before downsampling is
    concatenated (on channels) at the matching up level.

    Args:
        input_dim: Channels of a sequence element (10: xyz + rot6d + width).
        cond_dim: Width of the condition tokens (the perceiver latents).
        down_dims: Channels per level.
        layers_per_block: ResNet (+ attention) layers per level.
        kernel_size: Odd kernel size of the convolutions.
        num_groups: GroupNorm groups; must divide every entry of ``down_dims``.
        num_heads: Attention heads; must divide every entry of ``down_dims``.
        step_embed_dim: Width of the diffusion-step embedding (its MLP is 4x wider).
        dropout: Dropout in the ResNet and attention blocks (the official code uses none).
    """

    def __init__(
        self,
        input_dim: int = 10,
        cond_dim: int = 512,
        down_dims: Sequence[int] = (256, 512, 1024),
        layers_per_block: int = 2,
        kernel_size: int = 3,
        num_groups: int = 8,
        num_heads: int = 8,
        step_embed_dim: int = 512,
        dropout: float = 0.0,
    ):
        super().__init__()
        down_dims = tuple(down_dims)
        check_unet_arguments(
            down_dims,
            kernel_size,
            num_groups,
            num_heads,
            input_dim=input_dim,
            cond_dim=cond_dim,
            layers_per_block=layers_per_block,
            step_embed_dim=step_embed_dim,
        )
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout=}")
        self.down_dims = down_dims
        num_levels = len(down_dims)
        # The length is halved once per level but the last.
        self.length_multiple = 2 ** (num_levels - 1)

        def level(dim_in: int, dim_out: int, attention: bool, resample: str | None) -> UNetLevel1D:
            resnets = [
                ResNetBlock1D(
                    dim_in if i == 0 else dim_out, dim_out, step_embed_dim, kernel_size, num_groups, dropout
                )
                for i in range(layers_per_block)
            ]
            attentions = [
                TransformerBlock(dim_out, num_heads, cross_attention_dim=cond_dim, dropout=dropout)
                for _ in range(layers_per_block if attention else 0)
            ]
            return UNetLevel1D(resnets, attentions, resample)

        self.step_embedding = DiffusionStepEmbedding(step_embed_dim, 4 * step_embed_dim)
        self.cond_norm = nn.LayerNorm(cond_dim)
        self.conv_in = Conv1d(input_dim, down_dims[0], kernel_size, padding=kernel_size // 2)

        level_dims = list(zip((down_dims[0], *down_dims[:-1]), down_dims, strict=True))  # (in, out)
        self.down_blocks = nn.ModuleList(
            level(
                dim_in, dim_out, attention=i < num_levels - 1, resample="down" if i < num_levels - 1 else None
            )
            for i, (dim_in, dim_out) in enumerate(level_dims)
        )
        self.mid_block = MidBlock1D(
            down_dims[-1], step_embed_dim, cond_dim, 1, kernel_size, num_groups, num_heads, dropout
        )
        # Input = previous output (dim_in channels) concatenated with the skip (dim_in channels).
        self.up_blocks = nn.ModuleList(
            level(2 * dim_in, dim_out, attention=i > 0, resample="up" if i < num_levels - 1 else None)
            for i, (dim_out, dim_in) in enumerate(reversed(level_dims))
        )
        self.conv_out = nn.Sequential(
            nn.GroupNorm(num_groups, down_dims[0]),
            nn.Mish(),
            Conv1d(down_dims[0], input_dim, kernel_size, padding=kernel_size // 2),
        )

        self.apply(self._init_weights)
        self._rescale_blocks()

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        # As the official code: trunc_normal(0.02) on every Linear/Conv/ConvTranspose weight, zero biases;
        # norms keep PyTorch's (1, 0).
        if isinstance(module, (nn.Linear, nn.Conv1d, nn.ConvTranspose1d)):
            nn.init.trunc_normal_(module.weight, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)

    def _rescale_blocks(self) -> None:
        # As the official `_rescale_blocks`: divide the weight (not the bias) of EVERY Linear, Conv1d and
        # ConvTranspose1d inside a level -- ResNet convs, FiLM, 1x1 residual, q/k/v/out projections,
        # feed-forward, down/upsampler -- by sqrt(2 * depth), where depth = 1..n along the down path,
        # n + 1 for the mid block and n..1 along the up path (the last up level, nearest the output, is 1).
        # The step MLP, conv_in, conv_out and the norms are not rescaled.
        num_levels = len(self.down_blocks)
        depths = [
            *((block, i + 1) for i, block in enumerate(self.down_blocks)),
            (self.mid_block, num_levels + 1),
            *((block, num_levels - i) for i, block in enumerate(self.up_blocks)),
        ]
        with torch.no_grad():
            for block, depth in depths:
                for module in block.modules():
                    if isinstance(module, (nn.Linear, nn.Conv1d, nn.ConvTranspose1d)):
                        module.weight.div_(math.sqrt(2.0 * depth))

    def fix_condition(self, cond: torch.Tensor) -> FixedCondition:
        """(B, M, cond_dim) condition tokens, normalized, with every cross-attention's keys and values of
        them, for all the denoising steps of one prediction."""
        tokens = self.cond_norm(cond)
        attentions = [
            m.cross_attn for m in self.modules() if isinstance(m, TransformerBlock) and m.cross_attn
        ]
        return FixedCondition(tokens, {attention: attention.key_value(tokens) for attention in attentions})

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor | int | float, cond: torch.Tensor | FixedCondition
    ) -> torch.Tensor:
        """Predict the noise of a noisy sequence.

        Args:
            sample: (B, L, input_dim) noisy sequence (in CAGE: T_o proprio steps ++ T_a noisy actions).
            timestep: Diffusion step k: a number, a 0-d tensor or (B,) tensor (long or float).
            cond: (B, M, cond_dim) condition tokens (the perceiver latents), or `fix_condition`'s.

        Returns:
            (B, L, input_dim)
        """
        if sample.dim() != 3 or len(cond.shape) != 3 or cond.shape[0] != sample.shape[0]:
            raise ValueError(
                f"sample must be (B, L, D) and cond (B, M, D_c) with the same B, "
                f"got {tuple(sample.shape)} and {tuple(cond.shape)}"
            )
        batch, length, _ = sample.shape

        # 1. Diffusion step -> (B, E).
        timesteps = batch_timesteps(timestep, batch, sample.device)
        step_embedding = self.step_embedding(timesteps).to(sample.dtype)

        # 2. Condition tokens, normalized once for every cross-attention.
        if not isinstance(cond, FixedCondition):
            cond = self.cond_norm(cond)

        # 3. Pad the length to a multiple of 2**(levels-1), repeating the last element.
        x = pad_length(rearrange(sample, "b l d -> b d l"), self.length_multiple)
        x = self.conv_in(x)  # (b, c0, l)

        # 4. Down path (keeping each level's pre-downsampling output), mid block, up path.
        skips = []
        for block in self.down_blocks:
            x, skip = block(x, step_embedding, cond)
            skips.append(skip)
        x = self.mid_block(x, step_embedding, cond)
        for block in self.up_blocks:
            x, _ = block(torch.cat([x, skips.pop()], dim=1), step_embedding, cond)

        # 5. Output head, back to (B, L, input_dim) without the padding.
        x = self.conv_out(x)
        return rearrange(x[..., :length], "b d l -> b l d")


class ConditionalUnet1D(nn.Module):
    """Diffusion Policy's CNN noise predictor: FiLM on (step embedding ++ flattened observation condition).

    Down path: one level per entry of ``down_dims`` (the first maps ``input_dim`` channels straight to
    ``down_dims[0]``, there is no input conv), each halving the length but the last. Mid: one level at the
    bottleneck width. Up path: ``len(down_dims) - 1`` levels, each doubling the length, fed with the skip of
    the matching down level; as in DP, the skip of the first down level is not used. Output: Conv block +
    1x1 conv. PyTorch's default initialization, as in DP.

    Args:
        input_dim: Channels of a sequence element (10: xyz + rot6d + width).
        global_cond_dim: Width G of the flattened observation condition.
        down_dims: Channels per level (DP: 256-512-1024; RISE: 256-512).
        layers_per_block: Residual blocks per level (2 in DP, mid block included).
        kernel_size: Odd kernel size of the convolutions (5 in the DP and RISE configs).
        num_groups: GroupNorm groups; must divide every entry of ``down_dims``.
        step_embed_dim: Width of the sinusoidal step embedding (DP image configs: 128; RISE: 256); its
            Mish MLP is 4x wider.
        film_scale: FiLM with a scale as well as a shift (DP's ``cond_predict_scale``).
    """

    def __init__(
        self,
        input_dim: int = 10,
        global_cond_dim: int = 2048,
        down_dims: Sequence[int] = (256, 512, 1024),
        layers_per_block: int = 2,
        kernel_size: int = 5,
        num_groups: int = 8,
        step_embed_dim: int = 128,
        film_scale: bool = True,
    ):
        super().__init__()
        down_dims = tuple(down_dims)
        check_unet_arguments(
            down_dims,
            kernel_size,
            num_groups,
            input_dim=input_dim,
            global_cond_dim=global_cond_dim,
            layers_per_block=layers_per_block,
            step_embed_dim=step_embed_dim,
        )
        self.down_dims, self.global_cond_dim = down_dims, global_cond_dim
        num_levels = len(down_dims)
        self.length_multiple = 2 ** (num_levels - 1)
        cond_dim = step_embed_dim + global_cond_dim

        def level(dim_in: int, dim_out: int, resample: str | None) -> UNetLevel1D:
            resnets = [
                ConditionalResidualBlock1D(
                    dim_in if i == 0 else dim_out, dim_out, cond_dim, kernel_size, num_groups, film_scale
                )
                for i in range(layers_per_block)
            ]
            return UNetLevel1D(resnets, resample=resample)

        self.step_embedding = DiffusionStepEmbedding(step_embed_dim, 4 * step_embed_dim, activation="mish")
        level_dims = list(zip((input_dim, *down_dims[:-1]), down_dims, strict=True))  # (in, out)
        self.down_blocks = nn.ModuleList(
            level(dim_in, dim_out, "down" if i < num_levels - 1 else None)
            for i, (dim_in, dim_out) in enumerate(level_dims)
        )
        self.mid_block = level(down_dims[-1], down_dims[-1], None)
        self.up_blocks = nn.ModuleList(
            level(2 * dim_out, dim_in, "up") for dim_in, dim_out in reversed(level_dims[1:])
        )
        self.conv_out = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, num_groups),
            Conv1d(down_dims[0], input_dim, 1),
        )

    def global_condition(self, cond: torch.Tensor) -> torch.Tensor:
        """(B, G) or (B, M, D) tokens -> the (B, G) global condition, its width checked."""
        if cond.dim() < 2:
            raise ValueError(f"cond must be (B, G) or (B, M, D), got {tuple(cond.shape)}")
        global_cond = rearrange(cond, "b ... -> b (...)")
        if global_cond.shape[1] != self.global_cond_dim:
            raise ValueError(
                f"cond flattens to {global_cond.shape[1]} features, expected {self.global_cond_dim=}"
            )
        return global_cond

    def fix_condition(self, cond: torch.Tensor) -> FixedCondition:
        """The (B, G) global condition with every FiLM layer's projection of it, for all the denoising steps
        of one prediction: each FiLM layer reads step embedding ++ condition, and only the step's half
        changes from step to step."""
        global_cond = self.global_condition(cond)
        blocks = [m for m in self.modules() if isinstance(m, ConditionalResidualBlock1D)]
        return FixedCondition(global_cond, {block: block.project_condition(global_cond) for block in blocks})

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor | int | float,
        cond: torch.Tensor | FixedCondition,
    ) -> torch.Tensor:
        """Predict the noise of a noisy sequence.

        Args:
            sample: (B, L, input_dim) noisy sequence.
            timestep: Diffusion step k: a number, a 0-d tensor or (B,) tensor (long or float).
            cond: (B, G) global condition, (B, M, D) tokens that are flattened to G = M * D, or
                `fix_condition`'s.

        Returns:
            (B, L, input_dim)
        """
        if sample.dim() != 3 or len(cond.shape) < 2 or cond.shape[0] != sample.shape[0]:
            raise ValueError(
                f"sample must be (B, L, D) and cond (B, G) or (B, M, D) with the same B, "
                f"got {tuple(sample.shape)} and {tuple(cond.shape)}"
            )
        batch, length, _ = sample.shape

        # 1. FiLM condition: step embedding ++ observation features -> (B, E + G), or the step embedding
        #    beside the fixed projections of the features.
        timesteps = batch_timesteps(timestep, batch, sample.device)
        step_embedding = self.step_embedding(timesteps).to(sample.dtype)
        if isinstance(cond, FixedCondition):
            film_cond = FilmAtStep(step_embedding, cond)
        else:
            film_cond = torch.cat([step_embedding, self.global_condition(cond).to(sample.dtype)], dim=-1)

        # 2. Pad the length to a multiple of 2**(levels-1), repeating the last element.
        x = pad_length(rearrange(sample, "b l d -> b d l"), self.length_multiple)

        # 3. Down path, mid level, up path (which pops the skips from the bottom up).
        skips = []
        for block in self.down_blocks:
            x, skip = block(x, film_cond)
            skips.append(skip)
        x, _ = self.mid_block(x, film_cond)
        for block in self.up_blocks:
            x, _ = block(torch.cat([x, skips.pop()], dim=1), film_cond)

        # 4. Output head, back to (B, L, input_dim) without the padding.
        x = self.conv_out(x)
        return rearrange(x[..., :length], "b d l -> b l d")
