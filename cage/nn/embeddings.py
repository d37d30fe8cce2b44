"""Sinusoidal timestep embeddings and the diffusion-step MLP of the Attn-UNet."""

from __future__ import annotations

import math

import torch
from torch import nn


def timestep_embedding(
    timesteps: torch.Tensor,
    dim: int,
    flip_sin_to_cos: bool = False,
    downscale_freq_shift: float = 1.0,
    max_period: float = 10000,
) -> torch.Tensor:
    """Sinusoidal embedding, equal to diffusers' `get_timestep_embedding` (with ``scale=1``).

    Frequency i of the ``dim // 2`` is ``max_period ** (-i / (dim // 2 - downscale_freq_shift))``; the
    output is ``[sin, cos]`` (``[cos, sin]`` when flipped), zero-padded by one column when ``dim`` is odd.

    Args:
        timesteps: (B,) integer or fractional steps.
        dim: Output width.
        flip_sin_to_cos: Put the cosines first.
        downscale_freq_shift: Shift of the frequency denominator (1 in the official CAGE code).
        max_period: Longest period.

    Returns:
        float32 (B, dim)
    """
    if timesteps.dim() != 1:
        raise ValueError(f"timesteps must be 1-D (B,), got shape {tuple(timesteps.shape)}")
    half = dim // 2
    exponent = -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=timesteps.device)
    frequencies = torch.exp(exponent / (half - downscale_freq_shift))  # (half,)
    angles = timesteps[:, None].float() * frequencies[None, :]  # (B, half)
    embedding = torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)
    if flip_sin_to_cos:
        embedding = torch.cat([embedding[:, half:], embedding[:, :half]], dim=-1)
    if dim % 2 == 1:
        embedding = torch.nn.functional.pad(embedding, (0, 1))
    return embedding


class DiffusionStepEmbedding(nn.Module):
    """Diffusion step k -> sinusoidal(dim) -> Linear(dim, hidden) -> SiLU -> Linear(hidden, dim).

    The sinusoid uses ``flip_sin_to_cos=False, downscale_freq_shift=1``, as the official CAGE code.

    Args:
        dim: Embedding width (512 in CAGE).
        hidden: Hidden width of the MLP (4 * 512 in CAGE).
    """

    def __init__(self, dim: int = 512, hidden: int = 2048):
        super().__init__()
        if dim <= 0 or hidden <= 0:
            raise ValueError(f"dim and hidden must be positive, got {dim=}, {hidden=}")
        self.dim = dim
        self.linear_in = nn.Linear(dim, hidden)
        self.act = nn.SiLU()
        self.linear_out = nn.Linear(hidden, dim)

    def forward(self, timesteps: torch.Tensor) -> torch.Tensor:
        """(B,) steps -> (B, dim), in the dtype of the MLP's weights."""
        embedding = timestep_embedding(timesteps, self.dim).to(self.linear_in.weight.dtype)
        return self.linear_out(self.act(self.linear_in(embedding)))
