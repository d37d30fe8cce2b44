"""ResNet image encoders trained from scratch, with GroupNorm and a spatial-softmax pooler (Diffusion Policy).

Diffusion Policy swaps every BatchNorm of its ResNet for GroupNorm (``replace_bn_with_gn``: C / 16 groups
of 16 channels), because BatchNorm statistics and EMA weights do not mix, and pools the last feature map
with robomimic's ``SpatialSoftmax``: a 1x1 conv to K keypoint maps, a softmax over each map and its
expected (x, y) position, giving 2K features. CAGE's DP baseline uses ResNet-50 with K = 256 (512
features): 23,508,032 trunk + 524,544 keypoint-conv parameters = 24,032,576 per camera, as in the official
code (REFERENCE.md section 4). GroupNorm has the same affine parameters as BatchNorm, so the count does
not depend on the norm.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import torch
from einops import rearrange
from torch import nn
from torchvision.models import resnet18, resnet34, resnet50

from cage.constants import IMAGENET_MEAN, IMAGENET_STD

ResNetName = Literal["resnet18", "resnet34", "resnet50"]
_RESNETS = {"resnet18": resnet18, "resnet34": resnet34, "resnet50": resnet50}
GROUP_NORM_CHANNELS = 16  # channels per group, as DP's replace_bn_with_gn(features_per_group=16)


def resnet_trunk(name: ResNetName = "resnet50") -> nn.Sequential:
    """A torchvision ResNet with random weights and GroupNorm, without its average pool and classifier.

    Args:
        name: "resnet18", "resnet34" or "resnet50".

    Returns:
        A module mapping (N, 3, H, W) images to (N, C, H / 32, W / 32) features (C = 512 or 2048).
    """
    if name not in _RESNETS:
        raise ValueError(f"unknown ResNet {name!r}; expected one of {sorted(_RESNETS)}")
    model = _RESNETS[name](
        weights=None, norm_layer=lambda channels: nn.GroupNorm(channels // GROUP_NORM_CHANNELS, channels)
    )
    trunk = nn.Sequential(*list(model.children())[:-2])  # drop avgpool and fc
    trunk.out_channels = model.fc.in_features
    return trunk


class SpatialSoftmax(nn.Module):
    """Keypoint pooling: 1x1 conv to K maps, softmax over each map, its expected (x, y) in [-1, 1].

    As robomimic's ``SpatialSoftmax`` with a fixed temperature of 1 and no variance output.

    Args:
        in_channels: Channels C of the feature map.
        num_keypoints: K; the output has 2K features, ordered (x_1, y_1, x_2, y_2, ...).
    """

    def __init__(self, in_channels: int, num_keypoints: int):
        super().__init__()
        if in_channels <= 0 or num_keypoints <= 0:
            raise ValueError(f"need positive sizes, got {in_channels=} {num_keypoints=}")
        self.keypoints = nn.Conv2d(in_channels, num_keypoints, kernel_size=1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) -> (N, 2K) expected keypoint coordinates."""
        height, width = features.shape[-2:]
        logits = rearrange(self.keypoints(features), "n k h w -> n k (h w)")
        attention = logits.float().softmax(dim=-1)  # (n, k, h*w)
        ys, xs = torch.meshgrid(
            torch.linspace(-1.0, 1.0, height, device=features.device),
            torch.linspace(-1.0, 1.0, width, device=features.device),
            indexing="ij",
        )
        grid = torch.stack([xs.flatten(), ys.flatten()], dim=-1)  # (h*w, 2): x, y
        expected = attention @ grid  # (n, k, 2)
        return rearrange(expected, "n k xy -> n (k xy)").to(features.dtype)


class KeypointTokens(nn.Module):
    """K keypoints' (x, y) -> K tokens: a Linear(2 -> D) of its own for each keypoint.

    Args:
        num_keypoints: K.
        dim: Token width D.
    """

    def __init__(self, num_keypoints: int, dim: int):
        super().__init__()
        bound = 2**-0.5  # nn.Linear's default init for 2 inputs
        self.weight = nn.Parameter(torch.empty(num_keypoints, 2, dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num_keypoints, dim).uniform_(-bound, bound))

    def forward(self, keypoints: torch.Tensor) -> torch.Tensor:
        """(F, 2K) coordinates, ordered (x_1, y_1, x_2, ...) -> (F, K, D) tokens."""
        xy = rearrange(keypoints, "f (k xy) -> f k xy", xy=2)
        return torch.einsum("fkc,kcd->fkd", xy, self.weight) + self.bias


class KeypointEncoder(nn.Module):
    """One convolutional trunk + SpatialSoftmax per camera: one token per frame (its 2K coordinates), or
    one per keypoint.

    Args:
        cameras: Camera names, in the order of the output's camera axis.
        make_trunk: builds one camera's trunk, (N, 3, H, W) -> (N, C, h, w), with ``out_channels`` = C.
        out_dim: Token width D; the pooler finds K = D / 2 keypoints.
        keypoint_tokens: one token per keypoint (`KeypointTokens`, L = K) instead of one per frame (L = 1),
            so that an attention over the tokens can weigh each keypoint on its own, as the perceiver
            weighs DINOv2's patches.
    """

    def __init__(
        self,
        cameras: Sequence[str],
        make_trunk: Callable[[], nn.Module],
        out_dim: int,
        keypoint_tokens: bool = False,
    ):
        super().__init__()
        cameras = tuple(cameras)
        if not cameras or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be non-empty and unique, got {cameras=}")
        if out_dim <= 0 or out_dim % 2:
            raise ValueError(f"out_dim must be even (2 coordinates per keypoint), got {out_dim=}")
        self.cameras = cameras
        self.out_dim = out_dim
        self.trunks = nn.ModuleDict({camera: make_trunk() for camera in cameras})
        channels = self.trunks[cameras[0]].out_channels
        self.poolers = nn.ModuleDict({camera: SpatialSoftmax(channels, out_dim // 2) for camera in cameras})
        self.keypoint_tokens = (
            nn.ModuleDict({camera: KeypointTokens(out_dim // 2, out_dim) for camera in cameras})
            if keypoint_tokens
            else None
        )
        mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32)
        std = torch.tensor(IMAGENET_STD, dtype=torch.float32)
        self.register_buffer("image_mean", rearrange(mean, "c -> 1 c 1 1"), persistent=False)
        self.register_buffer("image_std", rearrange(std, "c -> 1 c 1 1"), persistent=False)

    def forward(self, images: dict[str, torch.Tensor]) -> torch.Tensor:
        """Encode every camera's frames.

        Args:
            images: camera -> uint8 (B, T, 3, S, S) RGB frames; every camera of ``self.cameras`` present
                with the same (B, T).

        Returns:
            (B, N_cam, T, L, out_dim): L tokens per camera and frame (1, or K with ``keypoint_tokens``),
            cameras in ``self.cameras`` order.
        """
        missing = [camera for camera in self.cameras if camera not in images]
        if missing:
            raise ValueError(f"images lacks cameras {missing}; it has {sorted(images)}")
        shapes = {camera: tuple(images[camera].shape) for camera in self.cameras}
        first = shapes[self.cameras[0]]
        if len(first) != 5 or first[2] != 3 or any(shape[:2] != first[:2] for shape in shapes.values()):
            raise ValueError(f"images must all be uint8 (B, T, 3, S, S) with the same B, T, got {shapes}")
        frames = {camera: rearrange(images[camera], "b t c h w -> (b t) c h w") for camera in self.cameras}
        tokens = self.encode_frames(frames)
        return torch.stack(
            [rearrange(tokens[camera], "(b t) l d -> b t l d", b=first[0]) for camera in self.cameras], dim=1
        )  # (b, n, t, l, d)

    def encode_frames(self, frames: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """camera -> uint8 (F, 3, S, S) frames, any of the cameras -> camera -> (F, L, out_dim) tokens."""
        tokens = {}
        for camera, camera_frames in frames.items():
            pixels = (camera_frames.to(self.image_mean.dtype) / 255.0 - self.image_mean) / self.image_std
            keypoints = self.poolers[camera](self.trunks[camera](pixels))  # (f, 2k)
            if self.keypoint_tokens is None:
                tokens[camera] = rearrange(keypoints, "f d -> f 1 d")
            else:
                tokens[camera] = self.keypoint_tokens[camera](keypoints)  # (f, k, d)
        return tokens


class ResNetEncoder(KeypointEncoder):
    """One ResNet (GroupNorm, random init) + SpatialSoftmax per camera, one feature vector per frame.

    Args:
        cameras: Camera names, in the order of the output's camera axis.
        resnet: "resnet18", "resnet34" or "resnet50" (CAGE's DP baseline: ResNet-50).
        out_dim: Feature width D per frame, 2 x the keypoints (512: 256 keypoints, as DP in CAGE).
    """

    def __init__(self, cameras: Sequence[str], resnet: ResNetName = "resnet50", out_dim: int = 512):
        if resnet not in _RESNETS:  # before any trunk is built
            raise ValueError(f"unknown ResNet {resnet!r}; expected one of {sorted(_RESNETS)}")
        super().__init__(cameras, lambda: resnet_trunk(resnet), out_dim)
