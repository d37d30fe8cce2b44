"""Attn-UNet noise predictor of CAGE (paper, Sec. "Diffusion Action Head with Attention").

The diffusion step k conditions every ResNet block through FiLM; the observation latents condition the
network only through cross-attention. Structure, widths and initialization follow the official code
(`model/diffusion/conditional_unet1d.py: ConditionalAttnUnet1D`, `model/diffusion/blocks.py`) so the
parameter count matches exactly (88,557,834 at the paper configuration with 10-D actions).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from cage.nn.attention import TransformerBlock
from cage.nn.embeddings import DiffusionStepEmbedding


class ResNetBlock1D(nn.Module):
    """Norm-first residual block: GN -> Mish -> Conv -> GN -> FiLM -> Mish -> Dropout -> Conv, + residual.

    FiLM is ``x * (1 + scale) + shift`` with (scale, shift) = Linear(Mish(step embedding)).

    Args:
        in_channels: Input channels.
        out_channels: Output channels; a 1x1 conv matches the residual when they differ.
        step_embed_dim: Width of the diffusion-step embedding.
        kernel_size: Odd convolution kernel size.
        num_groups: GroupNorm groups.
        dropout: Dropout before the second convolution.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        step_embed_dim: int,
        kernel_size: int = 3,
        num_groups: int = 8,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.act = nn.Mish()
        self.norm1 = nn.GroupNorm(num_groups, in_channels)
        self.conv1 = nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2)
        self.norm2 = nn.GroupNorm(num_groups, out_channels)
        self.film = nn.Linear(step_embed_dim, 2 * out_channels)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = nn.Conv1d(out_channels, out_channels, kernel_size, padding=kernel_size // 2)
        self.residual = (
            nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, x: torch.Tensor, step_embedding: torch.Tensor) -> torch.Tensor:
        """(B, C_in, L), (B, E) -> (B, C_out, L)."""
        h = self.conv1(self.act(self.norm1(x)))
        scale, shift = rearrange(self.film(self.act(step_embedding)), "b c -> b c 1").chunk(2, dim=1)
        h = self.norm2(h) * (1 + scale) + shift
        h = self.conv2(self.dropout(self.act(h)))
        return h + self.residual(x)


def _attend(block: TransformerBlock, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    """Run a `TransformerBlock` over the channels-last tokens of (B, C, L) features."""
    tokens = block(rearrange(x, "b c l -> b l c"), cond=cond)
    return rearrange(tokens, "b l c -> b c l")


class UNetLevel1D(nn.Module):
    """One level of the down or up path: ``num_layers`` x (ResNet [+ attention]), then an optional resample.

    Args:
        in_channels: Channels entering the first ResNet (skip channels included on the up path).
        out_channels: Channels of every later layer.
        step_embed_dim: Width of the diffusion-step embedding.
        cond_dim: Width of the condition tokens (used when ``add_attention``).
        num_layers: ResNet blocks (each followed by an attention block when ``add_attention``).
        add_attention: Whether to add self- + cross-attention after every ResNet.
        resample: ``"down"`` (Conv1d k3 s2 p1), ``"up"`` (ConvTranspose1d k4 s2 p1) or None.
        kernel_size, num_groups, num_heads, dropout: As in `AttnUnet1D`.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        step_embed_dim: int,
        cond_dim: int,
        num_layers: int,
        add_attention: bool,
        resample: str | None,
        kernel_size: int,
        num_groups: int,
        num_heads: int,
        dropout: float,
    ):
        super().__init__()
        if resample not in ("down", "up", None):
            raise ValueError(f"resample must be 'down', 'up' or None, got {resample=}")
        self.resnets = nn.ModuleList(
            ResNetBlock1D(
                in_channels if i == 0 else out_channels,
                out_channels,
                step_embed_dim,
                kernel_size,
                num_groups,
                dropout,
            )
            for i in range(num_layers)
        )
        self.attentions = nn.ModuleList(
            TransformerBlock(out_channels, num_heads, cross_attention_dim=cond_dim, dropout=dropout)
            for _ in range(num_layers if add_attention else 0)
        )
        self.resample = nn.Identity()
        if resample == "down":
            self.resample = nn.Conv1d(out_channels, out_channels, 3, stride=2, padding=1)
        elif resample == "up":
            self.resample = nn.ConvTranspose1d(out_channels, out_channels, 4, stride=2, padding=1)

    def forward(
        self, x: torch.Tensor, step_embedding: torch.Tensor, cond: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, C_in, L) -> (resampled (B, C_out, L'), features before resampling (B, C_out, L))."""
        for i, resnet in enumerate(self.resnets):
            x = resnet(x, step_embedding)
            if self.attentions:
                x = _attend(self.attentions[i], x, cond)
        return self.resample(x), x


class MidBlock1D(nn.Module):
    """ResNet, then ``num_layers`` x (attention, ResNet), at the bottleneck width."""

    def __init__(
        self,
        channels: int,
        step_embed_dim: int,
        cond_dim: int,
        num_layers: int,
        kernel_size: int,
        num_groups: int,
        num_heads: int,
        dropout: float,
    ):
        super().__init__()
        self.resnets = nn.ModuleList(
            ResNetBlock1D(channels, channels, step_embed_dim, kernel_size, num_groups, dropout)
            for _ in range(num_layers + 1)
        )
        self.attentions = nn.ModuleList(
            TransformerBlock(channels, num_heads, cross_attention_dim=cond_dim, dropout=dropout)
            for _ in range(num_layers)
        )

    def forward(self, x: torch.Tensor, step_embedding: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """(B, C, L) -> (B, C, L)."""
        x = self.resnets[0](x, step_embedding)
        for attention, resnet in zip(self.attentions, self.resnets[1:], strict=True):
            x = resnet(_attend(attention, x, cond), step_embedding)
        return x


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
        positive = dict(
            input_dim=input_dim,
            cond_dim=cond_dim,
            layers_per_block=layers_per_block,
            num_groups=num_groups,
            num_heads=num_heads,
            step_embed_dim=step_embed_dim,
        )
        for name, value in positive.items():
            if value <= 0:
                raise ValueError(f"{name} must be positive, got {name}={value}")
        if not down_dims or any(d <= 0 or d % num_groups or d % num_heads for d in down_dims):
            raise ValueError(
                f"down_dims must be non-empty, positive multiples of {num_groups=} and {num_heads=}, "
                f"got {down_dims=}"
            )
        if kernel_size <= 0 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd so convolutions keep the length, got {kernel_size=}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout=}")
        self.down_dims = down_dims
        num_levels = len(down_dims)
        # The length is halved once per level but the last.
        self.length_multiple = 2 ** (num_levels - 1)
        blocks = dict(
            step_embed_dim=step_embed_dim,
            cond_dim=cond_dim,
            num_layers=layers_per_block,
            kernel_size=kernel_size,
            num_groups=num_groups,
            num_heads=num_heads,
            dropout=dropout,
        )

        self.step_embedding = DiffusionStepEmbedding(step_embed_dim, 4 * step_embed_dim)
        self.cond_norm = nn.LayerNorm(cond_dim)
        self.conv_in = nn.Conv1d(input_dim, down_dims[0], kernel_size, padding=kernel_size // 2)

        level_dims = list(zip((down_dims[0], *down_dims[:-1]), down_dims, strict=True))  # (in, out)
        self.down_blocks = nn.ModuleList()
        for i, (dim_in, dim_out) in enumerate(level_dims):
            last = i == num_levels - 1
            resample = None if last else "down"
            self.down_blocks.append(
                UNetLevel1D(dim_in, dim_out, add_attention=not last, resample=resample, **blocks)
            )
        self.mid_block = MidBlock1D(down_dims[-1], **{**blocks, "num_layers": 1})
        self.up_blocks = nn.ModuleList()
        for i, (dim_out, dim_in) in enumerate(reversed(level_dims)):
            # Input = previous output (dim_in channels) concatenated with the skip (dim_in channels).
            resample = None if i == num_levels - 1 else "up"
            self.up_blocks.append(
                UNetLevel1D(2 * dim_in, dim_out, add_attention=i > 0, resample=resample, **blocks)
            )
        self.conv_out = nn.Sequential(
            nn.GroupNorm(num_groups, down_dims[0]),
            nn.Mish(),
            nn.Conv1d(down_dims[0], input_dim, kernel_size, padding=kernel_size // 2),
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

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor | int | float, cond: torch.Tensor
    ) -> torch.Tensor:
        """Predict the noise of a noisy sequence.

        Args:
            sample: (B, L, input_dim) noisy sequence (in CAGE: T_o proprio steps ++ T_a noisy actions).
            timestep: Diffusion step k: a number, a 0-d tensor or (B,) tensor (long or float).
            cond: (B, M, cond_dim) condition tokens (the perceiver latents).

        Returns:
            (B, L, input_dim)
        """
        if sample.dim() != 3 or cond.dim() != 3 or cond.shape[0] != sample.shape[0]:
            raise ValueError(
                f"sample must be (B, L, D) and cond (B, M, D_c) with the same B, "
                f"got {tuple(sample.shape)} and {tuple(cond.shape)}"
            )
        batch, length, _ = sample.shape

        # 1. Diffusion step -> (B, E).
        timesteps = torch.as_tensor(timestep, device=sample.device)
        if timesteps.dim() == 0:
            timesteps = timesteps.expand(batch)
        if timesteps.shape != (batch,):
            raise ValueError(f"timestep must be a scalar or ({batch},), got shape {tuple(timesteps.shape)}")
        step_embedding = self.step_embedding(timesteps).to(sample.dtype)

        # 2. Condition tokens, normalized once for every cross-attention.
        cond = self.cond_norm(cond)

        # 3. Pad the length to a multiple of 2**(levels-1), repeating the last element. Deviation from the
        #    official code, which only works when L is such a multiple (L = 4 + 20 = 24 there).
        x = rearrange(sample, "b l d -> b d l")
        padding = -length % self.length_multiple
        if padding:
            x = F.pad(x, (0, padding), mode="replicate")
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
