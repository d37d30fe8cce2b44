"""Causal Observation Perceiver (paper, Sec. "Causal Perceiver for Token Compression").

The N_cam x T_o x L observation tokens are compressed into T_o latents: latent t cross-attends to the
tokens of every camera at observation steps <= t, then the latents pass causal self-attention blocks.
"""

from __future__ import annotations

import torch
from einops import rearrange, repeat
from torch import nn

from cage.nn.attention import TransformerBlock


class CausalObservationPerceiver(nn.Module):
    """Compress observation tokens (B, N_cam, T, L, D) into T causal latents (B, T, D).

    Structure of the official code (`model/perceiver.py`): learnable latents (1, T, D) drawn from
    randn, a LayerNorm on the flattened tokens, one cross-attention-only `TransformerBlock`, then
    ``num_layers`` self-attention-only blocks, all with the lower-triangular causal mask.

    Args:
        num_latents: Number of latents T, one per observation step (T_o = 4 in CAGE).
        dim: Width D of both the observation tokens and the latents.
        num_layers: Causal self-attention blocks after the cross-attention block.
        num_heads: Attention heads per block.
        dropout: Dropout inside every block (0.1 in the paper).
        attention_dropout: Dropout on the attention weights; ``None`` means ``dropout`` (the official
            code has none there).
    """

    def __init__(
        self,
        num_latents: int = 4,
        dim: int = 512,
        num_layers: int = 4,
        num_heads: int = 8,
        dropout: float = 0.1,
        attention_dropout: float | None = None,
    ):
        super().__init__()
        if num_latents <= 0:
            raise ValueError(f"num_latents must be positive, got {num_latents=}")
        if num_layers < 0:
            raise ValueError(f"num_layers must be >= 0, got {num_layers=}")
        self.num_latents = num_latents
        self.dim = dim
        self.latents = nn.Parameter(torch.randn(1, num_latents, dim))  # (1, t, d)
        self.token_norm = nn.LayerNorm(dim)
        blocks = dict(dropout=dropout, attention_dropout=attention_dropout)
        self.cross_block = TransformerBlock(
            dim, num_heads, cross_attention_dim=dim, self_attention=False, **blocks
        )
        self.self_blocks = nn.ModuleList(
            TransformerBlock(dim, num_heads, **blocks) for _ in range(num_layers)
        )

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """Compress the observation tokens.

        Args:
            tokens: (B, N_cam, T, L, D) encoder tokens per camera, observation step and patch, with
                T == ``num_latents``.

        Returns:
            (B, T, D): latent t summarizes every camera's observations up to step t.
        """
        if tokens.dim() != 5:
            raise ValueError(f"tokens must be (B, N_cam, T, L, D), got shape {tuple(tokens.shape)}")
        batch, num_cameras, steps, num_tokens, dim = tokens.shape
        if steps != self.num_latents or dim != self.dim:
            raise ValueError(
                f"tokens must have T={self.num_latents} steps and D={self.dim} channels, "
                f"got shape {tuple(tokens.shape)}"
            )
        # The flattening order (camera, step, token) must match the column order of cross_mask.
        tokens = self.token_norm(rearrange(tokens, "b n t l d -> b (n t l) d"))

        causal = torch.ones(steps, steps, dtype=torch.bool, device=tokens.device).tril()  # (t, s)
        cross_mask = repeat(causal, "t s -> t (n s l)", n=num_cameras, l=num_tokens)  # (t, n*t*l)

        latents = self.latents.expand(batch, -1, -1)  # (b, t, d)
        latents = self.cross_block(latents, cond=tokens, cross_mask=cross_mask)
        for block in self.self_blocks:
            latents = block(latents, self_mask=causal)
        return latents


class TokenAverage(nn.Module):
    """The perceiver ablated (paper, ablation table, "- Causal Obs. Perceiver"): each frame's mean token.

    (B, N_cam, T, L, D) -> (B, N_cam * T, D): one token per camera and observation step, the mean over its
    L patch tokens (for a one-token-per-frame encoder, e.g. `ResNetEncoder`, the identity). No parameters,
    no mixing across cameras or time: that is what the causal perceiver adds.
    """

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, N_cam, T, L, D) -> (B, N_cam * T, D), ordered (camera, step)."""
        if tokens.dim() != 5:
            raise ValueError(f"tokens must be (B, N_cam, T, L, D), got shape {tuple(tokens.shape)}")
        return rearrange(tokens.mean(dim=3), "b n t d -> b (n t) d")
