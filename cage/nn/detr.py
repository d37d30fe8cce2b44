"""DETR-style transformer with a learned readout query, as RISE (and ACT) use it (`policy/transformer.py`).

Post-norm layers (``x = LayerNorm(x + f(x))``) with ReLU feed-forwards; the positional encoding is added
to the queries and keys of every attention but never to the values; the encoder has no final norm, the
decoder has one. The decoder starts from zero targets whose query positions are learned embeddings, one
per readout token. Xavier-uniform initialization of every matrix, as DETR's ``_reset_parameters``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class _FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float):
        super().__init__()
        self.linear1 = nn.Linear(dim, hidden)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear2(self.dropout(F.relu(self.linear1(x))))


class PostNormEncoderLayer(nn.Module):
    """Self-attention (positions on q, k) and a ReLU feed-forward, each followed by residual + LayerNorm."""

    def __init__(self, dim: int, num_heads: int, ff_dim: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, num_heads, dropout=dropout, batch_first=True)
        self.ff = _FeedForward(dim, ff_dim, dropout)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.dropout1, self.dropout2 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, padding_mask: torch.Tensor) -> torch.Tensor:
        """(B, N, D) tokens, (B, N, D) positional encodings, (B, N) True = padded -> (B, N, D)."""
        q = k = x + pos
        attended = self.self_attn(q, k, x, key_padding_mask=padding_mask, need_weights=False)[0]
        x = self.norm1(x + self.dropout1(attended))
        return self.norm2(x + self.dropout2(self.ff(x)))


class PostNormDecoderLayer(nn.Module):
    """Self-attention over the queries, cross-attention to the memory, feed-forward; post-norm."""

    def __init__(self, dim: int, num_heads: int, ff_dim: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, num_heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, num_heads, dropout=dropout, batch_first=True)
        self.ff = _FeedForward(dim, ff_dim, dropout)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.dropout1, self.dropout2, self.dropout3 = (
            nn.Dropout(dropout),
            nn.Dropout(dropout),
            nn.Dropout(dropout),
        )

    def forward(
        self,
        target: torch.Tensor,
        query_pos: torch.Tensor,
        memory: torch.Tensor,
        pos: torch.Tensor,
        padding_mask: torch.Tensor,
    ) -> torch.Tensor:
        """Targets, query positions (B, Q, D); memory, positions (B, N, D); padding (B, N) -> (B, Q, D)."""
        q = k = target + query_pos
        target = self.norm1(target + self.dropout1(self.self_attn(q, k, target, need_weights=False)[0]))
        attended = self.cross_attn(
            target + query_pos, memory + pos, memory, key_padding_mask=padding_mask, need_weights=False
        )[0]
        target = self.norm2(target + self.dropout2(attended))
        return self.norm3(target + self.dropout3(self.ff(target)))


class ReadoutTransformer(nn.Module):
    """Encoder over the tokens, then a decoder whose learned queries read them out.

    Args:
        dim: Token width d (512 in RISE).
        num_heads: Attention heads (8).
        num_encoder_layers: Encoder layers (4).
        num_decoder_layers: Decoder layers (1).
        ff_dim: Feed-forward hidden width (2048).
        dropout: Dropout on attention weights, residual branches and inside the feed-forward (0.1).
        num_readouts: Readout queries (RISE: 1, ``nn.Embedding(1, 512)``).
    """

    def __init__(
        self,
        dim: int = 512,
        num_heads: int = 8,
        num_encoder_layers: int = 4,
        num_decoder_layers: int = 1,
        ff_dim: int = 2048,
        dropout: float = 0.1,
        num_readouts: int = 1,
    ):
        super().__init__()
        if dim % num_heads or num_encoder_layers < 0 or num_decoder_layers < 1 or num_readouts < 1:
            raise ValueError(
                f"need dim divisible by num_heads and >= 1 decoder layer / readout, got {dim=} {num_heads=} "
                f"{num_encoder_layers=} {num_decoder_layers=} {num_readouts=}"
            )
        self.encoder = nn.ModuleList(
            PostNormEncoderLayer(dim, num_heads, ff_dim, dropout) for _ in range(num_encoder_layers)
        )
        self.decoder = nn.ModuleList(
            PostNormDecoderLayer(dim, num_heads, ff_dim, dropout) for _ in range(num_decoder_layers)
        )
        self.decoder_norm = nn.LayerNorm(dim)
        for parameter in self.parameters():
            if parameter.dim() > 1:
                nn.init.xavier_uniform_(parameter)
        # Not part of DETR's transformer (RISE's policy owns it): PyTorch's N(0, 1) embedding init.
        self.readout = nn.Embedding(num_readouts, dim)

    def forward(self, tokens: torch.Tensor, pos: torch.Tensor, padding_mask: torch.Tensor) -> torch.Tensor:
        """Read the tokens out.

        Args:
            tokens: (B, N, D) input tokens.
            pos: (B, N, D) their positional encodings.
            padding_mask: (B, N) bool, True where a token is padding (each row needs one False).

        Returns:
            (B, num_readouts, D)
        """
        memory = tokens
        for layer in self.encoder:
            memory = layer(memory, pos, padding_mask)
        query_pos = self.readout.weight.expand(tokens.shape[0], -1, -1).to(tokens.dtype)  # (B, Q, D)
        target = torch.zeros_like(query_pos)
        for layer in self.decoder:
            target = layer(target, query_pos, memory, pos, padding_mask)
        return self.decoder_norm(target)
