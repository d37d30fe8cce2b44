"""Sinusoidal embeddings: diffusion steps (and their MLP), 3-D positions of point-cloud tokens."""

from __future__ import annotations

from typing import Literal

import torch
from diffusers.models.embeddings import get_timestep_embedding
from torch import nn


def timestep_embedding(
    timesteps: torch.Tensor,
    dim: int,
    flip_sin_to_cos: bool = False,
    downscale_freq_shift: float = 1.0,
    max_period: float = 10000,
) -> torch.Tensor:
    """diffusers' `get_timestep_embedding` (``scale=1``), with the 1-D steps it assumes checked.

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
    return get_timestep_embedding(
        timesteps, dim, flip_sin_to_cos, downscale_freq_shift, scale=1, max_period=int(max_period)
    )


class DiffusionStepEmbedding(nn.Module):
    """Diffusion step k -> sinusoidal(dim) -> Linear(dim, hidden) -> SiLU | Mish -> Linear(hidden, dim).

    The sinusoid uses ``flip_sin_to_cos=False, downscale_freq_shift=1``, as the official CAGE code; this
    is also Diffusion Policy's ``SinusoidalPosEmb`` (frequencies ``10000 ** (-i / (dim / 2 - 1))``).

    Args:
        dim: Embedding width (512 in CAGE, 128 in DP's image configs).
        hidden: Hidden width of the MLP (4 * dim in both).
        activation: "silu" (CAGE, diffusers' ``TimestepEmbedding``) or "mish" (Diffusion Policy).
    """

    def __init__(self, dim: int = 512, hidden: int = 2048, activation: Literal["silu", "mish"] = "silu"):
        super().__init__()
        if dim <= 0 or hidden <= 0:
            raise ValueError(f"dim and hidden must be positive, got {dim=}, {hidden=}")
        if activation not in ("silu", "mish"):
            raise ValueError(f"activation must be 'silu' or 'mish', got {activation=}")
        self.dim = dim
        self.linear_in = nn.Linear(dim, hidden)
        self.act = nn.SiLU() if activation == "silu" else nn.Mish()
        self.linear_out = nn.Linear(hidden, dim)

    def forward(self, timesteps: torch.Tensor) -> torch.Tensor:
        """(B,) steps -> (B, dim), in the dtype of the MLP's weights."""
        embedding = timestep_embedding(timesteps, self.dim).to(self.linear_in.weight.dtype)
        return self.linear_out(self.act(self.linear_in(embedding)))


def sinusoidal_position_encoding_3d(
    positions: torch.Tensor, dim: int, temperature: float = 10000
) -> torch.Tensor:
    """Sinusoidal encoding of 3-D positions, the axes split as RISE's ``SparsePositionalEncoding`` does.

    The ``dim`` channels go ``dim // 3`` to x, ``dim // 3`` to y and the rest to z (170/170/172 for 512).
    Within an axis of n channels, channel pair (2k, 2k+1) is ``sin, cos`` of ``p / temperature ** (2k / n)``
    (interleaved, as there). RISE looks integer voxel coordinates up in a table; this computes the same
    values for any real position, so token centres need not be rounded.

    Args:
        positions: (..., 3) positions in the unit the frequencies are meant for (RISE: 5 mm voxels,
            offset to be non-negative).
        dim: Output width, at least 6.
        temperature: Longest wavelength scale.

    Returns:
        float32 (..., dim)
    """
    if positions.shape[-1] != 3 or dim < 6:
        raise ValueError(f"need positions (..., 3) and dim >= 6, got {tuple(positions.shape)} and {dim=}")
    split = (dim // 3, dim // 3, dim - 2 * (dim // 3))
    encodings = []
    for axis, steps in enumerate(split):
        channel = torch.arange(steps, dtype=torch.float32, device=positions.device)
        wavelengths = temperature ** (2 * torch.div(channel, 2, rounding_mode="floor") / steps)  # (n,)
        angles = positions[..., axis : axis + 1].float() / wavelengths  # (..., n)
        # Even channels take the sine, odd ones the cosine of the same frequency.
        encodings.append(torch.where(channel % 2 == 0, angles.sin(), angles.cos()))
    return torch.cat(encodings, dim=-1)
