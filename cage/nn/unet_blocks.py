"""Building blocks of the 1-D UNets over action sequences (`cage.nn.unet1d`).

Two residual blocks, because the two reference implementations really differ there:

- `ResNetBlock1D` (CAGE's Attn-UNet, `model/diffusion/blocks.py`): norm first, FiLM ``x * (1 + scale) +
  shift`` from the diffusion step only.
- `ConditionalResidualBlock1D` (Diffusion Policy, `conditional_unet1d.py`): conv first, FiLM ``scale * x +
  shift`` (or ``x + shift``) from the step embedding concatenated with the global observation condition.

Everything around them is shared: a `UNetLevel1D` is ``n`` residual blocks, each optionally followed by an
attention block, then an optional down/upsampling, and it hands back its features before resampling as
the skip connection; both UNets use the same resamplers, timestep handling and length padding.

diffusers has look-alikes (`Conv1dBlock`, `Downsample1D` / `Upsample1D`, `ResidualTemporalBlock1D`): the
same layers under other names (``conv1d`` / ``group_norm``, ``conv``), where these keep the module layout of
the official code (Diffusion Policy's ``block.0``-``block.2``, a bare resampling conv): the parity tests
compare layouts one to one, and a converter of official checkpoints (none yet) would rename prefixes only.
The sinusoidal step embedding is diffusers' own (`cage.nn.embeddings.timestep_embedding`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from cage.nn.attention import FixedCondition, TransformerBlock
from cage.nn.conv import Conv1d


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
        self.out_channels = out_channels
        self.act = nn.Mish()
        self.norm1 = nn.GroupNorm(num_groups, in_channels)
        self.conv1 = Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2)
        self.norm2 = nn.GroupNorm(num_groups, out_channels)
        self.film = nn.Linear(step_embed_dim, 2 * out_channels)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = Conv1d(out_channels, out_channels, kernel_size, padding=kernel_size // 2)
        self.residual = Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, step_embedding: torch.Tensor) -> torch.Tensor:
        """(B, C_in, L), (B, E) -> (B, C_out, L)."""
        h = self.conv1(self.act(self.norm1(x)))
        scale, shift = rearrange(self.film(self.act(step_embedding)), "b c -> b c 1").chunk(2, dim=1)
        h = self.norm2(h) * (1 + scale) + shift
        h = self.conv2(self.dropout(self.act(h)))
        return h + self.residual(x)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish (Diffusion Policy's ``Conv1dBlock``); the length is kept."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, num_groups: int = 8):
        super().__init__(
            Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(num_groups, out_channels),
            nn.Mish(),
        )


class FilmAtStep(NamedTuple):
    """What a `ConditionalResidualBlock1D` reads at one denoising step of a fixed condition
    (`ConditionalUnet1D.fix_condition`)."""

    step_embedding: torch.Tensor  # (B, E)
    fixed: FixedCondition  # each block's projection of the global condition


class ConditionalResidualBlock1D(nn.Module):
    """Conv-first residual block of Diffusion Policy: Conv block -> FiLM -> Conv block, + residual.

    FiLM is ``scale * x + shift`` (``film_scale``; no ``1 +``, as in DP) or ``x + shift``, with
    (scale, shift) = Linear(Mish(cond)), cond being the step embedding concatenated with the global
    observation condition.

    Args:
        in_channels: Input channels.
        out_channels: Output channels; a 1x1 conv matches the residual when they differ.
        cond_dim: Width of the FiLM condition (step embedding + global condition).
        kernel_size: Odd convolution kernel size (5 in DP's configs).
        num_groups: GroupNorm groups.
        film_scale: Predict a scale as well as a shift (DP's ``cond_predict_scale``).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        cond_dim: int,
        kernel_size: int = 5,
        num_groups: int = 8,
        film_scale: bool = True,
    ):
        super().__init__()
        self.out_channels = out_channels
        self.film_scale = film_scale
        self.block1 = Conv1dBlock(in_channels, out_channels, kernel_size, num_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, (2 if film_scale else 1) * out_channels))
        self.block2 = Conv1dBlock(out_channels, out_channels, kernel_size, num_groups)
        self.residual = Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor | FilmAtStep) -> torch.Tensor:
        """(B, C_in, L), (B, cond_dim) or a step of a fixed condition -> (B, C_out, L)."""
        h = self.block1(x)
        if isinstance(cond, FilmAtStep):  # the step embedding's half of the projection, + the fixed half
            step = cond.step_embedding
            film = F.linear(self.film[0](step), self.film[1].weight[:, : step.shape[1]])
            film = film + cond.fixed.projection(self)
        else:
            film = self.film(cond)
        film = rearrange(film, "b c -> b c 1")
        if self.film_scale:
            scale, shift = film.chunk(2, dim=1)  # DP: scale first, then bias
            h = scale * h + shift
        else:
            h = h + film
        return self.block2(h) + self.residual(x)

    def project_condition(self, global_cond: torch.Tensor) -> torch.Tensor:
        """(B, G) -> (B, F): the FiLM projection of the condition (its last G inputs), bias included."""
        linear = self.film[1]
        weight = linear.weight[:, linear.in_features - global_cond.shape[1] :]
        return F.linear(self.film[0](global_cond), weight, linear.bias)


def _attend(block: TransformerBlock, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    """Run a `TransformerBlock` over the channels-last tokens of (B, C, L) features."""
    tokens = block(rearrange(x, "b c l -> b l c"), cond=cond)
    return rearrange(tokens, "b l c -> b c l")


class UNetLevel1D(nn.Module):
    """One level of a UNet path: residual blocks [each + attention], then an optional resample.

    Args:
        resnets: The residual blocks (`ResNetBlock1D` or `ConditionalResidualBlock1D`), in order; each is
            called as ``resnet(x, film_cond)`` and has an ``out_channels`` attribute.
        attentions: Empty, or one `TransformerBlock` (self- + cross-attention) after each residual block.
        resample: ``"down"`` (Conv1d k3 s2 p1), ``"up"`` (ConvTranspose1d k4 s2 p1) or None.
    """

    def __init__(
        self,
        resnets: Sequence[nn.Module],
        attentions: Sequence[TransformerBlock] = (),
        resample: Literal["down", "up"] | None = None,
    ):
        super().__init__()
        if not resnets or (attentions and len(attentions) != len(resnets)):
            raise ValueError(
                f"need >= 1 residual block and 0 or one attention per block, got {len(resnets)} and "
                f"{len(attentions)}"
            )
        self.resnets = nn.ModuleList(resnets)
        self.attentions = nn.ModuleList(attentions)
        channels = resnets[-1].out_channels
        if resample == "down":
            self.resample = Conv1d(channels, channels, 3, stride=2, padding=1)
        elif resample == "up":
            self.resample = nn.ConvTranspose1d(channels, channels, 4, stride=2, padding=1)
        elif resample is None:
            self.resample = nn.Identity()
        else:
            raise ValueError(f"resample must be 'down', 'up' or None, got {resample=}")

    def forward(
        self, x: torch.Tensor, film_cond: torch.Tensor, cond: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the level.

        Args:
            x: (B, C_in, L) features.
            film_cond: (B, E) what the residual blocks' FiLM reads.
            cond: (B, M, D_c) condition tokens of the attention blocks (None without attention).

        Returns:
            The resampled output (B, C_out, L') and the features before resampling (B, C_out, L).
        """
        for i, resnet in enumerate(self.resnets):
            x = resnet(x, film_cond)
            if self.attentions:
                x = _attend(self.attentions[i], x, cond)
        return self.resample(x), x


class MidBlock1D(nn.Module):
    """Attn-UNet bottleneck: ResNet, then ``num_layers`` x (attention, ResNet), at one width."""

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


def batch_timesteps(timestep: torch.Tensor | int | float, batch: int, device: torch.device) -> torch.Tensor:
    """A diffusion step given as a number, a 0-d tensor or a (B,) tensor -> (B,) tensor."""
    timesteps = torch.as_tensor(timestep, device=device)
    if timesteps.dim() == 0:
        timesteps = timesteps.expand(batch)
    if timesteps.shape != (batch,):
        raise ValueError(f"timestep must be a scalar or ({batch},), got shape {tuple(timesteps.shape)}")
    return timesteps


def pad_length(x: torch.Tensor, multiple: int) -> torch.Tensor:
    """Pad (B, C, L) on the right to a multiple of ``multiple`` by repeating the last element.

    Deviation from both reference UNets, which only work when L is such a multiple.
    """
    padding = -x.shape[-1] % multiple
    return F.pad(x, (0, padding), mode="replicate") if padding else x


def check_unet_arguments(
    down_dims: tuple[int, ...], kernel_size: int, num_groups: int, num_heads: int = 1, **positive: int
) -> None:
    """Validate the arguments both UNets share; the message shows the bad value."""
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
