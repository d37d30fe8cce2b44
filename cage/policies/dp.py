"""Diffusion Policy (CNN), as CAGE's baseline: ResNet-50 per camera -> flattened features -> FiLM UNet.

Chi et al., "Diffusion Policy: Visuomotor Policy Learning via Action Diffusion". The configuration is the
one of the baseline in the official CAGE code (`configs/diffusion_policy.yaml`, `model/policy.py`) and the
paper's appendix ("DP"): ResNet-50 trained from scratch with GroupNorm and a spatial-softmax pooler, one
per camera, both cameras, T_o = 2, T_a = 16, no proprioception, ConditionalUnet1D 256-512-1024 with
kernel 5 and FiLM scale, conditioned on the diffusion step (embedding 128) and the flattened features
(2 cameras x 2 frames x 512 = 2048). 140,420,618 parameters, as the official baseline.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any, Literal

import torch
from einops import rearrange
from torch import nn

from cage import constants as K
from cage.data.spec import DataSpec
from cage.nn import ConditionalUnet1D, ConvNetEncoder, ResNetEncoder
from cage.nn.resnet import ResNetName
from cage.policies.base import DiffusionPolicy


class DP(DiffusionPolicy):
    """The Diffusion Policy baseline.

    Args:
        cameras: cameras in encoding order (CAGE's DP: fixed, then in-hand).
        obs_horizon: T_o (2: "DP performs better with a shorter observation horizon").
        action_horizon: T_a (16).
        action_representation: "relative" to the current TCP pose (as CAGE's training code, which the
            baseline shares; the TCP is not an input, it only anchors the actions) or "absolute".
        image_size: encoder input side (224, as CAGE).
        resize_size: frames are resized to this before the crop (256).
        encoder: "resnet" (DP's) or "cnn": the small keypoint CNN of CAGE's CPU preset (`ConvNetEncoder`),
            for a DP on the same encoder budget.
        resnet: "resnet18" / "resnet34" / "resnet50" (CAGE's baseline: ResNet-50; DP's own: ResNet-18).
        cnn_channels: layer widths of the "cnn" encoder.
        feature_dim: features per camera and frame, 2 x the spatial-softmax keypoints (512).
        unet_down_dims: channel widths of the UNet levels.
        unet_kernel_size: temporal convolution kernel (5).
        unet_step_embed_dim: diffusion-step embedding size (128, DP's image configs).
        **kwargs: training and sampling options of `DiffusionPolicy` (lr, num_inference_steps, ...).
    """

    def __init__(
        self,
        cameras: Sequence[str] = ("fixed", "in_hand"),
        obs_horizon: int = 2,
        action_horizon: int = 16,
        action_representation: Literal["relative", "absolute"] = "relative",
        image_size: int = 224,
        resize_size: int = 256,
        encoder: Literal["resnet", "cnn"] = "resnet",
        resnet: ResNetName = "resnet50",
        cnn_channels: Sequence[int] = (32, 64, 64, 64),
        feature_dim: int = 512,
        unet_down_dims: Sequence[int] = (256, 512, 1024),
        unet_kernel_size: int = 5,
        unet_step_embed_dim: int = 128,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            cameras=cameras,
            obs_horizon=obs_horizon,
            action_horizon=action_horizon,
            action_representation=action_representation,
            image_size=image_size,
            resize_size=resize_size,
            **kwargs,
        )
        self.save_hyperparameters(logger=False)  # TrackedConfig logs them, prefixed (model/init_args/lr)
        # 1. Image encoder: one ResNet (GroupNorm, random init) or small CNN + spatial softmax per camera.
        if encoder == "resnet":
            self.encoder = ResNetEncoder(self.cameras, resnet=resnet, out_dim=feature_dim)
        elif encoder == "cnn":
            self.encoder = ConvNetEncoder(self.cameras, channels=cnn_channels, out_dim=feature_dim)
        else:
            raise ValueError(f"unknown encoder {encoder!r}; expected 'resnet' or 'cnn'")
        # 2. FiLM UNet on the step embedding ++ the N_cam x T_o features, flattened.
        self.noise_predictor = ConditionalUnet1D(
            input_dim=K.ACTION_DIM,
            global_cond_dim=len(self.cameras) * obs_horizon * feature_dim,
            down_dims=unet_down_dims,
            kernel_size=unet_kernel_size,
            step_embed_dim=unet_step_embed_dim,
        )

    @property
    def data_spec(self) -> DataSpec:
        return replace(super().data_spec, proprio=False)

    def encode_observations(self, batch: dict[str, Any]) -> torch.Tensor:
        """Images (camera -> uint8 (B, T_o, 3, S, S)) -> one feature per camera and frame (B, N * T_o, D)."""
        features = self.image_tokens(batch[K.IMAGES])  # (B, N, T_o, 1, D)
        return rearrange(features, "b n t 1 d -> b (n t) d")

    def predict_noise(
        self, noisy_actions: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor, batch: dict[str, Any]
    ) -> torch.Tensor:
        """(B, T_a, 10) noisy actions, (B,) steps, (B, N_cam * T_o, D) features -> (B, T_a, 10) noise.

        No proprioception: the UNet sees the noisy actions alone (DP in CAGE's comparison).
        """
        return self.noise_predictor(noisy_actions, timesteps, cond)

    def encoder_parameters(self) -> list[nn.Parameter]:
        return list(self.encoder.parameters())
