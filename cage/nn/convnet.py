"""A small keypoint CNN trained from scratch: the image encoder that fits a CPU budget.

The deep spatial-softmax encoders of visuomotor learning (Levine et al. 2016, "End-to-End Training of Deep
Visuomotor Policies"; Finn et al. 2016) keep a fine feature map and pool it into keypoint coordinates:
two strided convolutions to 1/4 of the input side, then stride-1 convolutions, then `SpatialSoftmax`.
At an 84 px crop the keypoints are expected positions over a 21 x 21 map, where a ResNet's last stage is
3 x 3, and a forward pass costs ~1/6 of ResNet-18's. The paper's DINOv2 cannot be trained from scratch
in an hour of CPU; a few keypoints that find an object can.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from cage.nn.resnet import GROUP_NORM_CHANNELS, KeypointEncoder


def conv_trunk(channels: Sequence[int] = (32, 64, 64, 64)) -> nn.Sequential:
    """Conv-GroupNorm-ReLU layers, the first two with stride 2, the rest with stride 1.

    Args:
        channels: output channels of each layer (at least two layers).

    Returns:
        A module mapping (N, 3, H, W) images to (N, channels[-1], H / 4, W / 4) features.
    """
    channels = tuple(int(c) for c in channels)
    if len(channels) < 2 or min(channels) <= 0:
        raise ValueError(f"need at least two positive channel widths, got {channels=}")
    layers: list[nn.Module] = []
    previous = 3
    for index, width in enumerate(channels):
        kernel, stride = (5, 2) if index == 0 else (3, 2 if index == 1 else 1)
        layers += [
            nn.Conv2d(previous, width, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.GroupNorm(max(width // GROUP_NORM_CHANNELS, 1), width),
            nn.ReLU(inplace=True),
        ]
        previous = width
    trunk = nn.Sequential(*layers)
    trunk.out_channels = previous
    return trunk


class ConvNetEncoder(KeypointEncoder):
    """One small CNN (`conv_trunk`) + SpatialSoftmax per camera: a token per frame, or per keypoint.

    Args:
        cameras: Camera names, in the order of the output's camera axis.
        channels: widths of the trunk's layers.
        out_dim: Token width D; D / 2 keypoints.
        keypoint_tokens: one token per keypoint instead of one per frame (`KeypointEncoder`).
    """

    def __init__(
        self,
        cameras: Sequence[str],
        channels: Sequence[int] = (32, 64, 64, 64),
        out_dim: int = 128,
        keypoint_tokens: bool = False,
    ) -> None:
        channels = tuple(channels)
        super().__init__(cameras, lambda: conv_trunk(channels), out_dim, keypoint_tokens)
