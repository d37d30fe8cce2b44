"""Building blocks of the policies: encoders, token compression, attention and the 1-D UNets."""

from __future__ import annotations

from typing import TYPE_CHECKING

from cage.nn.attention import TransformerBlock
from cage.nn.convnet import ConvNetEncoder, conv_trunk
from cage.nn.detr import ReadoutTransformer
from cage.nn.embeddings import DiffusionStepEmbedding, sinusoidal_position_encoding_3d, timestep_embedding
from cage.nn.perceiver import CausalObservationPerceiver, TokenAverage
from cage.nn.points import PointCloudEncoder, PointTokens, backproject_depth, random_rigid_motions
from cage.nn.resnet import KeypointEncoder, ResNetEncoder, SpatialSoftmax, resnet_trunk
from cage.nn.unet1d import AttnUnet1D, ConditionalUnet1D

if TYPE_CHECKING:
    from cage.nn.dinov2 import DINOv2Encoder

__all__ = [
    "AttnUnet1D",
    "CausalObservationPerceiver",
    "ConditionalUnet1D",
    "ConvNetEncoder",
    "DINOv2Encoder",
    "DiffusionStepEmbedding",
    "KeypointEncoder",
    "PointCloudEncoder",
    "PointTokens",
    "ReadoutTransformer",
    "ResNetEncoder",
    "SpatialSoftmax",
    "TokenAverage",
    "TransformerBlock",
    "backproject_depth",
    "conv_trunk",
    "random_rigid_motions",
    "resnet_trunk",
    "sinusoidal_position_encoding_3d",
    "timestep_embedding",
]


def __getattr__(name: str):
    # transformers and peft take seconds to import: load them only when the encoder is asked for.
    if name == "DINOv2Encoder":
        from cage.nn.dinov2 import DINOv2Encoder

        return DINOv2Encoder
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
