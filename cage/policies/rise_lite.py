"""RISE-lite: point cloud of the fixed camera -> sparse tokens -> transformer readout -> FiLM UNet.

Wang et al., "RISE: 3D Perception Makes Real-World Robot Imitation Simple and Effective" (official code
`policy/policy.py`), with the MinkowskiEngine sparse ResNet replaced by the pure-PyTorch
`PointCloudEncoder` (REFERENCE.md section 2, "RISE-lite"); everything after the tokens is RISE's: a
post-norm DETR transformer (4 encoder layers, 1 decoder layer, one readout query, d 512, 8 heads, FF 2048)
and a ConditionalUnet1D 256-512 (kernel 5, step embedding 256, FiLM scale) on the readout. T_o = 1,
T_a = 20, no proprioception, absolute actions in the fixed camera's frame (normalized with the data
module's workspace box, which `experiments/methods/rise_lite.yaml` sets to RISE's TRANS_MIN/MAX, widened
by the augmentation's shift as RISE's README advises). In training, RISE's spatial augmentation: a random
rigid motion (+-0.2 m, +-30 degrees per axis, about the cropped cloud's centroid) of the cloud and the
action chunk together.

Deliberate deviations from RISE:
- the cloud is built from the pixels the image crop covers (`eval_crop_source_pixels`), i.e. the centre
  square of the frame at ``image_size`` x ``image_size`` points, not the full 1280 x 720 frame, so that
  the colours are the (colour-jittered) images the data module serves;
- 16 DDIM steps at inference, as the paper's comparison table (RISE's own code samples 20);
- the spatial augmentation rotates about the mean of the cropped points, RISE's about the mean of its 5 mm
  voxels (denser near the camera here).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import torch
from einops import rearrange
from torch import nn

from cage import constants as K
from cage.data.actions import change_frame
from cage.data.augment import eval_crop_source_pixels
from cage.data.spec import DataSpec
from cage.nn import (
    ConditionalUnet1D,
    PointCloudEncoder,
    ReadoutTransformer,
    backproject_depth,
    random_rigid_motions,
)
from cage.policies.base import DiffusionPolicy

# A batch's spatially moved cloud (`RISELite.move_spatially`): (xyz, rgb, valid), cropped before the motion.
MOVED_CLOUD = "moved_cloud"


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
        spatial_translation: RISE's spatial augmentation in training: the largest shift of the cloud and
            the actions, metres per axis (0.2). 0 with ``spatial_rotation`` 0 turns it off.
        spatial_rotation: the largest rotation about each axis, degrees (30), about the cloud's centroid.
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
        spatial_translation: float = 0.2,
        spatial_rotation: float = 30.0,
        **kwargs: Any,
    ) -> None:
        if spatial_translation < 0 or spatial_rotation < 0:
            raise ValueError(
                f"spatial augmentation ranges must be >= 0, got {spatial_translation=} {spatial_rotation=}"
            )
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
        self.spatial_translation, self.spatial_rotation = spatial_translation, spatial_rotation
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

    def point_cloud(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """RGB-D of the current frame -> the camera-frame cloud of the pixels the image crop covers.

        Args:
            batch: ``IMAGES`` camera -> uint8 (B, 1, 3, S, S); ``DEPTH`` camera -> (B, 1, H, W) metres at
                full resolution; ``INTRINSICS`` camera -> (B, 3, 3) of the full-resolution frame.

        Returns:
            xyz (B, S * S, 3) metres, ImageNet-normalized rgb (B, S * S, 3) as RISE's point colours, and
            valid (B, S * S) bool: a depth was measured.
        """
        camera = self.cameras[0]
        depth = batch[K.DEPTH][camera][:, -1]  # (B, H, W)
        rows, cols = eval_crop_source_pixels(*depth.shape[-2:], self.image_size, self.resize_size)
        xyz = backproject_depth(depth, batch[K.INTRINSICS][camera], rows, cols)  # (B, S, S, 3), camera frame
        rgb = rearrange(batch[K.IMAGES][camera][:, -1], "b c h w -> b h w c").float() / 255.0
        rgb = (rgb - self.image_mean) / self.image_std
        return (
            rearrange(xyz, "b h w c -> b (h w) c"),
            rearrange(rgb, "b h w c -> b (h w) c"),
            rearrange(xyz[..., 2] > 0, "b h w -> b (h w)"),
        )

    def encode_observations(self, batch: dict[str, Any]) -> torch.Tensor:
        """The cloud (`point_cloud`, or the batch's ``MOVED_CLOUD``) -> the readout token (B, 1, d)."""
        moved = batch.get(MOVED_CLOUD)
        xyz, rgb, valid = self.point_cloud(batch) if moved is None else moved
        tokens = self.point_encoder(xyz, rgb, valid, crop=moved is None)
        return self.transformer(tokens.features, tokens.position_embedding, tokens.padding_mask)

    def move_spatially(
        self, batch: dict[str, Any], generator: torch.Generator | None = None
    ) -> dict[str, Any]:
        """RISE's spatial augmentation of a training batch: each sample's cropped cloud and action chunk
        moved together by one random rigid motion about the cloud's centroid (`random_rigid_motions`).

        Returns:
            The batch with the moved ``ACTION`` (normalized, as served) and ``MOVED_CLOUD``.
        """
        xyz, rgb, valid = self.point_cloud(batch)
        valid = valid & self.point_encoder.in_workspace(xyz)
        count = valid.sum(-1, keepdim=True).clamp(min=1)
        centroid = torch.where(valid[..., None], xyz, 0.0).sum(1) / count  # (B, 3); 0 for an empty crop
        motion = random_rigid_motions(centroid, self.spatial_translation, self.spatial_rotation, generator)
        # Elementwise, not a matrix product: float32 metres under a bf16 autocast region too.
        moved_xyz = (motion[:, None, :3, :3] * xyz[:, :, None, :]).sum(-1) + motion[:, None, :3, 3]
        actions = change_frame(motion, self.action_codec.decode(batch[K.ACTION].float()))
        return {**batch, K.ACTION: self.action_codec.encode(actions), MOVED_CLOUD: (moved_xyz, rgb, valid)}

    def compute_loss(
        self, batch: dict[str, Any], noise: torch.Tensor | None = None, timesteps: torch.Tensor | None = None
    ) -> torch.Tensor:
        """`DiffusionPolicy.compute_loss`; in train mode, of the spatially moved batch (`move_spatially`)."""
        if self.training and (self.spatial_translation > 0 or self.spatial_rotation > 0):
            batch = self.move_spatially(batch)
        return super().compute_loss(batch, noise, timesteps)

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
