"""Building blocks of the policies: encoders, the causal perceiver, attention and the 1-D UNets."""

from __future__ import annotations

from typing import TYPE_CHECKING

from cage.nn.attention import TransformerBlock
from cage.nn.embeddings import DiffusionStepEmbedding, timestep_embedding
from cage.nn.perceiver import CausalObservationPerceiver
from cage.nn.unet1d import AttnUnet1D

if TYPE_CHECKING:
    from cage.nn.dinov2 import DINOv2Encoder

__all__ = [
    "AttnUnet1D",
    "CausalObservationPerceiver",
    "DINOv2Encoder",
    "DiffusionStepEmbedding",
    "TransformerBlock",
    "timestep_embedding",
]


def __getattr__(name: str):
    # transformers and peft take seconds to import: load them only when the encoder is asked for.
    if name == "DINOv2Encoder":
        from cage.nn.dinov2 import DINOv2Encoder

        return DINOv2Encoder
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
