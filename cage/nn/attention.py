"""Pre-LN transformer block shared by the causal observation perceiver and the Attn-UNet.

The block follows the one of the official CAGE code (`model/diffusion/blocks.py: TransformerBlock`),
which is built from diffusers' `Attention` and `FeedForward` at their defaults: q, k, v projections
without bias, an output projection with bias, a GEGLU feed-forward with hidden size 4 * dim, and every
sub-layer as ``x + f(LayerNorm(x))``. The parameter layout is the same, so the counts match exactly
(4,201,472 for one perceiver block at dim 512).

Why not diffusers' `Attention` / `BasicTransformerBlock` themselves: the paper puts dropout on each
attention block, and diffusers' `Attention` has none on the attention weights; its masks are additive
float masks repeated per head by its processors, where the perceiver's causal mask is one boolean (N, M)
passed to `scaled_dot_product_attention`; and this block has no sub-layer the official code does not use
(diffusers' carries optional norms, adapters and processors). The maths and parameter counts are theirs.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn


def _check_dropout(dropout: float, name: str = "dropout") -> None:
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"{name} must be in [0, 1), got {name}={dropout}")


class FixedCondition:
    """A condition with what each of a denoiser's modules computes from it alone, for all the DDIM steps of
    one prediction.

    The DDIM loop calls the denoiser at every step with the same condition: what a module computes from it
    alone is the same at all steps, so the UNets' ``fix_condition`` compute it once per prediction, all
    before the first step (nothing is written during the loop, which a compiled or CUDA-graph denoiser
    needs): the Attn-UNet's cross-attention keys and values of its tokens (B, M, Dc), the FiLM UNet's
    projections of its global condition (B, G).
    """

    def __init__(self, tokens: torch.Tensor, projections: Mapping[nn.Module, Any]) -> None:
        self.tokens = tokens
        self._projections = dict(projections)

    @property
    def shape(self) -> torch.Size:
        return self.tokens.shape

    def projection(self, module: nn.Module) -> Any:
        """What ``module`` computed from the condition (a cross-attention: its (B, h, M, d) keys, values)."""
        return self._projections[module]


class MultiHeadAttention(nn.Module):
    """Multi-head attention through `torch.nn.functional.scaled_dot_product_attention`.

    Args:
        dim: Width of the query tokens (and of the output).
        num_heads: Number of heads; each head has ``dim // num_heads`` channels.
        context_dim: Width of the key/value tokens for cross-attention; ``None`` means self-attention.
        dropout: Dropout on the output projection.
        attention_dropout: Dropout on the attention weights (training only); ``None`` means ``dropout``.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int = 8,
        context_dim: int | None = None,
        dropout: float = 0.0,
        attention_dropout: float | None = None,
    ):
        super().__init__()
        if dim <= 0 or num_heads <= 0 or dim % num_heads != 0:
            raise ValueError(f"dim must be a positive multiple of num_heads, got {dim=}, {num_heads=}")
        if context_dim is not None and context_dim <= 0:
            raise ValueError(f"context_dim must be positive, got {context_dim=}")
        attention_dropout = dropout if attention_dropout is None else attention_dropout
        _check_dropout(dropout)
        _check_dropout(attention_dropout, "attention_dropout")
        self.num_heads = num_heads
        self.attention_dropout = attention_dropout
        context_dim = dim if context_dim is None else context_dim
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_k = nn.Linear(context_dim, dim, bias=False)
        self.to_v = nn.Linear(context_dim, dim, bias=False)
        self.to_out = nn.Linear(dim, dim)
        self.out_dropout = nn.Dropout(dropout)

    def key_value(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, M, Dc) tokens -> their (B, h, M, d) keys and values."""
        k = rearrange(self.to_k(context), "b m (h d) -> b h m d", h=self.num_heads)
        v = rearrange(self.to_v(context), "b m (h d) -> b h m d", h=self.num_heads)
        return k, v

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | FixedCondition | None = None,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Attend from ``x`` to ``context`` (to ``x`` itself when ``context`` is None).

        Args:
            x: Query tokens (B, N, D).
            context: Key/value tokens (B, M, Dc) (a `FixedCondition` reuses their projections), or None
                for self-attention.
            mask: Boolean (N, M) or (B, N, M); True = may attend. Every row needs at least one True,
                otherwise that query's output is NaN.

        Returns:
            (B, N, D)
        """
        q = rearrange(self.to_q(x), "b n (h d) -> b h n d", h=self.num_heads)
        if isinstance(context, FixedCondition):
            k, v = context.projection(self)
        else:
            k, v = self.key_value(x if context is None else context)
        if mask is not None and mask.dim() == 3:
            mask = rearrange(mask, "b n m -> b 1 n m")  # broadcast over heads
        # SDPA applies dropout_p whatever the module's mode, so gate it on self.training.
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.attention_dropout if self.training else 0.0
        )
        out = rearrange(out, "b h n d -> b n (h d)")
        return self.out_dropout(self.to_out(out))


class GEGLUFeedForward(nn.Module):
    """diffusers' default `FeedForward`: Linear(dim -> 2 * hidden), ``a * gelu(gate)``, Linear(hidden -> dim).

    Args:
        dim: Token width.
        mult: Hidden width as a multiple of ``dim``.
        dropout: Dropout after the gated activation.
    """

    def __init__(self, dim: int, mult: int = 4, dropout: float = 0.0):
        super().__init__()
        hidden = dim * mult
        self.proj_in = nn.Linear(dim, 2 * hidden)
        self.dropout = nn.Dropout(dropout)
        self.proj_out = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, D) -> (B, N, D)."""
        # The first half is the value, the second the gate, as in diffusers' GEGLU.
        value, gate = self.proj_in(x).chunk(2, dim=-1)
        return self.proj_out(self.dropout(value * F.gelu(gate)))


class TransformerBlock(nn.Module):
    """Pre-LN block: [self-attention] -> [cross-attention] -> GEGLU feed-forward, each with a residual.

    Args:
        dim: Token width D.
        num_heads: Attention heads, each of ``dim // num_heads`` channels.
        cross_attention_dim: Width Dc of the condition tokens; ``None`` builds no cross-attention.
        self_attention: Whether to build the self-attention sub-layer. The perceiver's first block has
            cross-attention only.
        dropout: Dropout after each attention's output projection and inside the feed-forward.
        attention_dropout: Dropout on the attention weights (training only); ``None`` means ``dropout``.
            The paper asks for dropout "on each attention block"; the official code (diffusers'
            `Attention`) has none on the attention weights, which ``attention_dropout=0`` matches.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int = 8,
        cross_attention_dim: int | None = None,
        self_attention: bool = True,
        dropout: float = 0.1,
        attention_dropout: float | None = None,
    ):
        super().__init__()
        if not self_attention and cross_attention_dim is None:
            raise ValueError(
                f"a block needs self- or cross-attention, got {self_attention=}, {cross_attention_dim=}"
            )
        self.self_attn_norm = nn.LayerNorm(dim) if self_attention else None
        attention = dict(dropout=dropout, attention_dropout=attention_dropout)
        self.self_attn = MultiHeadAttention(dim, num_heads, **attention) if self_attention else None
        has_cross = cross_attention_dim is not None
        self.cross_attn_norm = nn.LayerNorm(dim) if has_cross else None
        self.cross_attn = (
            MultiHeadAttention(dim, num_heads, context_dim=cross_attention_dim, **attention)
            if has_cross
            else None
        )
        self.ff_norm = nn.LayerNorm(dim)
        self.ff = GEGLUFeedForward(dim, dropout=dropout)

    def forward(
        self,
        x: torch.Tensor,
        cond: torch.Tensor | FixedCondition | None = None,
        self_mask: torch.Tensor | None = None,
        cross_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Run the block.

        Args:
            x: Tokens (B, N, D).
            cond: Condition tokens (B, M, Dc); required when the block has cross-attention.
            self_mask: Boolean (N, N), True = attend; None attends everywhere.
            cross_mask: Boolean (N, M), True = attend; None attends everywhere.

        Returns:
            (B, N, D)
        """
        if self.self_attn is not None:
            x = x + self.self_attn(self.self_attn_norm(x), mask=self_mask)
        if self.cross_attn is not None:
            if cond is None:
                raise ValueError("this block has cross-attention: cond (B, M, Dc) is required, got None")
            # The condition tokens are not normalized here: the callers normalize them once up front.
            x = x + self.cross_attn(self.cross_attn_norm(x), context=cond, mask=cross_mask)
        return x + self.ff(self.ff_norm(x))
