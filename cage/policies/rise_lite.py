"""RISE-lite: point cloud of the fixed camera -> sparse tokens -> transformer readout -> FiLM UNet.

Wang et al., "RISE: 3D Perception Makes Real-World Robot Imitation Simple and Effective" (official code
`policy/policy.py`), with the MinkowskiEngine sparse ResNet replaced by the pure-PyTorch
`PointCloudEncoder` (REFERENCE.md section 2, "RISE-lite"); everything after the tokens is RISE's: a
post-norm DETR transformer (4 encoder layers, 1 decoder layer, one readout query, d 512, 8 heads, FF 2048)
and a ConditionalUnet1D 256-512 (kernel 5, step embedding 256, FiLM scale) on the readout. T_o = 1,
T_a = 20, no proprioception, absolute actions in the fixed camera's frame (normalized with the data
module's workspace box, which `experiments/methods/rise_lite.yaml` sets to RISE's TRANS_MIN/MAX).

Deliberate deviations from RISE:
- the cloud is built from the pixels the image crop covers (`eval_crop_source_pixels`), i.e. the centre
  square of the frame at ``image_size`` x ``image_size`` points, not the full 1280 x 720 frame, so that
  the colours are the (colour-jittered) images the data module serves;
- 16 DDIM steps at inference, as the paper's comparison table (RISE's own code samples 20).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import torch
from einops import rearrange
from torch import nn

from cage import constants as K
from cage.data.augment import eval_crop_source_pixels
from cage.data.spec import DataSpec
from cage.nn import ConditionalUnet1D, PointCloudEncoder, ReadoutTransformer, backproject_depth
from cage.policies.base import DiffusionPolicy


class RISELite(DiffusionPolicy):
    """RISE with a pure-PyTorch point-cloud encoder.

    Args:
        camera: the fixed RGB-D camera whose cloud is observed and whose frame the actions are in.
        action_horizon: T_a (20).
        image_size: side S of the image crop; the cloud has S x S points before cropping to the workspace.
        resize_size: frames are resized to this before the crop (= ``image_size``: no crop margin).
        workspace_low: (x, y, z) corner of the cloud's crop box in the camera frame, metres (RISE's
            WORKSPACE_MIN).
        workspace_high: the opposite corner (RISE's WORKSPACE_MAX).
        voxel_size: first-level voxel side in metres (RISE: 5 mm).
        point_strides: cell-size factor of each pooling level (product 32: 16 cm tokens, RISE's stride).
        point_channels: feature width after each pooling level.
        max_tokens: most tokens per cloud (RISE: 100).
        token_dim: token and transformer width d (512).
        transformer_heads: attention heads (8).
        encoder_layers: transformer encoder layers (4).
        decoder_layers: transformer decoder layers (1).
        ff_dim: transformer feed-forward width (2048).
        dropout: transformer dropout (0.1).
        unet_down_dims: channel widths of the UNet levels (256-512).
        unet_kernel_size: temporal convolution kernel (5).
        unet_step_embed_dim: diffusion-step embedding size (256).
        **kwargs: training and sampling options of `DiffusionPolicy` (lr, num_inference_steps, ...).
    """

    def __init__(
        self,
        camera: str = "fixed",
        action_horizon: int = 20,
        image_size: int = 224,
        resize_size: int = 224,
        workspace_low: Sequence[float] = (-0.5, -0.5, 0.0),
        workspace_high: Sequence[float] = (0.5, 0.5, 1.0),
        voxel_size: float = 0.005,
        point_strides: Sequence[int] = (4, 2, 2, 2),
        point_channels: Sequence[int] = (128, 256, 512, 512),
        max_tokens: int = 100,
        token_dim: int = 512,
        transformer_heads: int = 8,
        encoder_layers: int = 4,
        decoder_layers: int = 1,
        ff_dim: int = 2048,
        dropout: float = 0.1,
        unet_down_dims: Sequence[int] = (256, 512),
        unet_kernel_size: int = 5,
        unet_step_embed_dim: int = 256,
        **kwargs: Any,
    ) -> None:
        # RISE hard-codes one observation step and absolute actions.
        super().__init__(
            cameras=(camera,),
            obs_horizon=1,
            action_horizon=action_horizon,
            action_representation="absolute",
            image_size=image_size,
            resize_size=resize_size,
            **kwargs,
        )
        self.save_hyperparameters(logger=False)  # TrackedConfig logs them, prefixed (model/init_args/lr)
        # 1. Point-cloud encoder: cropped, voxelized cloud -> <= max_tokens tokens with 3-D positions.
        self.point_encoder = PointCloudEncoder(
            out_dim=token_dim,
            workspace_low=workspace_low,
            workspace_high=workspace_high,
            voxel_size=voxel_size,
            strides=point_strides,
            channels=point_channels,
            max_tokens=max_tokens,
        )
        # 2. Transformer: the tokens, read out by one learned query -> the global condition (B, 1, d).
        self.transformer = ReadoutTransformer(
            token_dim, transformer_heads, encoder_layers, decoder_layers, ff_dim, dropout
        )
        # 3. FiLM UNet on the step embedding ++ the readout.
        self.noise_predictor = ConditionalUnet1D(
            input_dim=K.ACTION_DIM,
            global_cond_dim=token_dim,
            down_dims=unet_down_dims,
            kernel_size=unet_kernel_size,
            step_embed_dim=unet_step_embed_dim,
        )
        mean = torch.tensor(K.IMAGENET_MEAN, dtype=torch.float32)
        std = torch.tensor(K.IMAGENET_STD, dtype=torch.float32)
        self.register_buffer("image_mean", mean, persistent=False)
        self.register_buffer("image_std", std, persistent=False)

    @property
    def data_spec(self) -> DataSpec:
        camera = self.cameras[0]
        return replace(super().data_spec, depth_cameras=(camera,), proprio=False, action_frame=camera)

    def encode_observations(self, batch: dict[str, Any]) -> torch.Tensor:
        """RGB-D of the current frame -> the readout token (B, 1, d).

        Args:
            batch: ``IMAGES`` camera -> uint8 (B, 1, 3, S, S); ``DEPTH`` camera -> (B, 1, H, W) metres at
                full resolution; ``INTRINSICS`` camera -> (B, 3, 3) of the full-resolution frame.
        """
        camera = self.cameras[0]
        depth = batch[K.DEPTH][camera][:, -1]  # (B, H, W)
        rows, cols = eval_crop_source_pixels(*depth.shape[-2:], self.image_size, self.resize_size)
        xyz = backproject_depth(depth, batch[K.INTRINSICS][camera], rows, cols)  # (B, S, S, 3), camera frame
        rgb = rearrange(batch[K.IMAGES][camera][:, -1], "b c h w -> b h w c").float() / 255.0
        rgb = (rgb - self.image_mean) / self.image_std  # ImageNet-normalized, as RISE's point colours
        tokens = self.point_encoder(
            rearrange(xyz, "b h w c -> b (h w) c"),
            rearrange(rgb, "b h w c -> b (h w) c"),
            valid=rearrange(xyz[..., 2] > 0, "b h w -> b (h w)"),
        )
        return self.transformer(tokens.features, tokens.position_embedding, tokens.padding_mask)

    def predict_noise(
        self, noisy_actions: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor, batch: dict[str, Any]
    ) -> torch.Tensor:
        """(B, T_a, 10) noisy camera-frame actions, (B,) steps, (B, 1, d) readout -> (B, T_a, 10) noise."""
        return self.noise_predictor(noisy_actions, timesteps, cond)

    def encoder_parameters(self) -> list[nn.Parameter]:
        return list(self.point_encoder.parameters())

    def setup(self, stage: str) -> None:
        super().setup(stage)
        datamodule = self._datamodule()
        if getattr(datamodule, "geometric_augmentation", False) and self.cameras[0] in getattr(
            datamodule, "geometric_cameras", ()
        ):
            # A warped image no longer lines up with the depth pixels the cloud is built from.
            raise ValueError(
                f"RISELite builds its cloud from camera {self.cameras[0]!r}'s image pixels: turn "
                "data.geometric_augmentation off or take the camera out of data.geometric_cameras"
            )
