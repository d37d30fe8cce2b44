"""CAGE: DINOv2 + LoRA encoder -> causal observation perceiver -> Attn-UNet diffusion head.

Xia et al., "CAGE: Causal Attention Enables Data-Efficient Generalizable Robotic Manipulation".
Defaults are the paper's configuration (Appendix, "Implementation Details"; official configs
`cage-real.yaml` + `model/attn_unet.yaml`): 115,339,530 trainable parameters.

Each box of the paper's figure has one argument that picks its contents, so that the ablations of the
paper's ablation table are configs (`experiments/ablations/`), not copies of this file:

- ``encoder``: "dinov2" (frozen DINOv2 + LoRA, 256 tokens per frame), "resnet" (a ResNet with GroupNorm
  and spatial softmax, trained from scratch: one token per frame, as Diffusion Policy's encoder) or "cnn"
  (a small keypoint CNN with spatial softmax, trained from scratch: the encoder of the CPU preset);
- ``compressor``: "causal_perceiver" (N_cam x T_o x L tokens -> T_o latents) or "average" (each frame's
  mean token: N_cam x T_o tokens);
- ``denoiser``: "attn_unet" (FiLM for the step, cross-attention to the tokens) or "film_unet" (Diffusion
  Policy's ConditionalUnet1D, FiLM on the step and the flattened tokens).

Whatever the pieces, the proprioception prefix and T_o stay CAGE's (the paper's footnote to the table).
``proprio_prefix=False`` drops the prefix (not a paper ablation: a probe of what the UNet learns from it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any, Literal, get_args

import torch
from torch import nn

from cage import constants as K
from cage.data.actions import Representation
from cage.data.augment import FrameResize
from cage.data.spec import DataSpec
from cage.nn import (
    AttnUnet1D,
    CausalObservationPerceiver,
    ConditionalUnet1D,
    ConvNetEncoder,
    DINOv2Encoder,
    ResNetEncoder,
    TokenAverage,
    timestep_embedding,
)
from cage.nn.resnet import ResNetName
from cage.policies.base import DiffusionPolicy

# The contents of each box of the figure.
Encoder = Literal["dinov2", "resnet", "cnn"]
Compressor = Literal["causal_perceiver", "average"]
Denoiser = Literal["attn_unet", "film_unet"]


class CAGE(DiffusionPolicy):
    """The CAGE policy.

    Args:
        cameras: cameras in encoding order (official: fixed, then in-hand).
        obs_horizon: T_o; also the number of perceiver latents.
        action_horizon: T_a.
        action_representation: "relative" (paper), "absolute", or "relative_normalized" (the official
            code's own scaling, for checkpoints imported from it: `cage.policies.official`).
        image_size: encoder input side (224: 256 patch tokens with patch 14).
        resize_size: frames are resized to this before the crop (256).
        frame_resize: how `predict_action` crops and resizes raw frames ("square_first", as training;
            "shorter_side", as the official inference, for imported checkpoints).
        encoder: image encoder box: "dinov2" (paper), "resnet" (ablation "- DINOv2") or "cnn" (a small
            keypoint CNN, `ConvNetEncoder`: the CPU stand-in for a pretrained DINOv2).
        compressor: token compression box: "causal_perceiver" (paper) or "average" (ablation
            "- Causal Obs. Perceiver").
        denoiser: noise predictor box: "attn_unet" (paper) or "film_unet" (ablation "- Attn-UNet").
        backbone: DINOv2 weights by Hugging Face name or local folder (pretrained, frozen), or a
            size name "vits14" / "vitb14" / "vitl14" / "vitg14" for random weights (tests, presets).
        backbone_overrides: Dinov2Config fields over a size name (e.g. a tiny encoder for CPU).
        token_dim: dimension of observation tokens, perceiver and UNet condition.
        lora_rank: LoRA rank on DINOv2's q/k/v projections (one adapter per camera).
        lora_alpha: LoRA alpha (rsLoRA scaling alpha / sqrt(rank)).
        lora_dropout: LoRA dropout.
        train_backbone: train DINOv2's shared base too (the paper freezes it; for random-init bases).
        gradient_checkpointing: recompute DINOv2's activations in the backward pass (the same gradients;
            full size on CPU: 1/3 of the activation memory for 1.4x the step time, benchmarks/train_step.py).
        resnet: ResNet of the "resnet" encoder ("resnet18" / "resnet34" / "resnet50"; DP in CAGE: 50).
        cnn_channels: layer widths of the "cnn" encoder.
        cnn_keypoint_tokens: the "cnn" encoder gives the perceiver a token per keypoint (token_dim / 2 of
            them per frame), not one per frame.
        perceiver_layers: causal self-attention blocks after the cross-attention block.
        perceiver_heads: attention heads in the perceiver.
        perceiver_dropout: dropout in the perceiver's blocks.
        perceiver_attention_dropout: dropout on the perceiver's attention weights; None means
            ``perceiver_dropout`` (the paper's "on each attention block"; the official code has none there).
        unet_down_dims: channel widths of the UNet levels.
        unet_layers_per_block: ResNet (+ attention) layers per UNet level.
        unet_kernel_size: temporal convolution kernel of the UNet (Attn-UNet: 3; DP's FiLM UNet: 5).
        unet_heads: attention heads in the Attn-UNet.
        unet_step_embed_dim: diffusion-step embedding size (Attn-UNet: 512; DP's FiLM UNet: 128).
        proprio_prefix: prefix the UNet's sample with the T_o clean proprioception frames (paper); False
            leaves the UNet the noisy actions alone, as DP (proprioception then only anchors relative
            actions).
        **kwargs: training and sampling options of `DiffusionPolicy` (lr, num_inference_steps, ...).
    """

    def __init__(
        self,
        cameras: Sequence[str] = ("fixed", "in_hand"),
        obs_horizon: int = 4,
        action_horizon: int = 20,
        action_representation: Representation = "relative",
        image_size: int = 224,
        resize_size: int = 256,
        frame_resize: FrameResize = "square_first",
        encoder: Encoder = "dinov2",
        compressor: Compressor = "causal_perceiver",
        denoiser: Denoiser = "attn_unet",
        backbone: str = "facebook/dinov2-large",
        backbone_overrides: dict[str, Any] | None = None,
        token_dim: int = 512,
        lora_rank: int = 16,
        lora_alpha: int = 16,
        lora_dropout: float = 0.1,
        train_backbone: bool = False,
        gradient_checkpointing: bool = False,
        resnet: ResNetName = "resnet50",
        cnn_channels: Sequence[int] = (32, 64, 64, 64),
        cnn_keypoint_tokens: bool = False,
        perceiver_layers: int = 4,
        perceiver_heads: int = 8,
        perceiver_dropout: float = 0.1,
        perceiver_attention_dropout: float | None = None,
        unet_down_dims: Sequence[int] = (256, 512, 1024),
        unet_layers_per_block: int = 2,
        unet_kernel_size: int = 3,
        unet_heads: int = 8,
        unet_step_embed_dim: int = 512,
        proprio_prefix: bool = True,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            cameras=cameras,
            obs_horizon=obs_horizon,
            action_horizon=action_horizon,
            action_representation=action_representation,
            image_size=image_size,
            resize_size=resize_size,
            frame_resize=frame_resize,
            **kwargs,
        )
        self.save_hyperparameters(logger=False)  # TrackedConfig logs them, prefixed (model/init_args/lr)
        for box, value, choices in (
            ("encoder", encoder, Encoder),
            ("compressor", compressor, Compressor),
            ("denoiser", denoiser, Denoiser),
        ):
            if value not in get_args(choices):
                raise ValueError(f"{box} must be one of {get_args(choices)}, got {box}={value!r}")
        self.uses_dinov2 = encoder == "dinov2"
        self.proprio_prefix = proprio_prefix
        # 1. Image encoder: one frozen DINOv2 shared by the cameras with one LoRA adapter per camera
        #    (B, N, T_o, 256, D); or one ResNet or small CNN per camera, from scratch (B, N, T_o, 1, D), the
        #    CNN's optionally a token per keypoint (B, N, T_o, D / 2, D).
        if self.uses_dinov2:
            self.encoder = DINOv2Encoder(
                cameras=self.cameras,
                backbone=backbone,
                backbone_overrides=backbone_overrides,
                out_dim=token_dim,
                lora_rank=lora_rank,
                lora_alpha=lora_alpha,
                lora_dropout=lora_dropout,
                train_backbone=train_backbone,
                gradient_checkpointing=gradient_checkpointing,
            )
        elif encoder == "resnet":
            self.encoder = ResNetEncoder(self.cameras, resnet=resnet, out_dim=token_dim)
        else:
            self.encoder = ConvNetEncoder(
                self.cameras, channels=cnn_channels, out_dim=token_dim, keypoint_tokens=cnn_keypoint_tokens
            )
        # Learnable, initialised as in the official code: sinusoidal over time, zeros per camera.
        self.obs_time_embedding = nn.Parameter(
            timestep_embedding(torch.arange(obs_horizon), token_dim)[None, None, :, None, :]
        )  # (1, 1, T_o, 1, D)
        self.camera_embedding = nn.Parameter(
            torch.zeros(1, len(self.cameras), 1, 1, token_dim)
        )  # (1, N, 1, 1, D)
        # 2. Compression: the causal observation perceiver, N_cam x T_o x L tokens -> T_o tokens; or the
        #    mean of each frame's tokens, N_cam x T_o tokens.
        if compressor == "causal_perceiver":
            self.perceiver = CausalObservationPerceiver(
                num_latents=obs_horizon,
                dim=token_dim,
                num_layers=perceiver_layers,
                num_heads=perceiver_heads,
                dropout=perceiver_dropout,
                attention_dropout=perceiver_attention_dropout,
            )
            num_cond_tokens = obs_horizon
        else:
            self.perceiver = TokenAverage()
            num_cond_tokens = len(self.cameras) * obs_horizon
        # 3. Denoiser: the Attn-UNet (FiLM for the diffusion step, cross-attention to the tokens); or DP's
        #    FiLM UNet on the step embedding and the flattened tokens.
        if denoiser == "attn_unet":
            self.noise_predictor = AttnUnet1D(
                input_dim=K.ACTION_DIM,
                cond_dim=token_dim,
                down_dims=unet_down_dims,
                layers_per_block=unet_layers_per_block,
                kernel_size=unet_kernel_size,
                num_heads=unet_heads,
                step_embed_dim=unet_step_embed_dim,
            )
        else:
            self.noise_predictor = ConditionalUnet1D(
                input_dim=K.ACTION_DIM,
                global_cond_dim=num_cond_tokens * token_dim,
                down_dims=unet_down_dims,
                layers_per_block=unet_layers_per_block,
                kernel_size=unet_kernel_size,
                step_embed_dim=unet_step_embed_dim,
            )

    @property
    def data_spec(self) -> DataSpec:
        return super().data_spec if self.proprio_prefix else replace(super().data_spec, proprio=False)

    def encode_observations(self, batch: dict[str, Any]) -> torch.Tensor:
        """Images (camera -> (B, T_o, 3, S, S) uint8) -> condition tokens (B, M, D).

        M = T_o with the causal perceiver, N_cam * T_o with the average.
        """
        tokens = self.image_tokens(batch[K.IMAGES])  # (B, N, T_o, L, D)
        tokens = tokens + self.obs_time_embedding + self.camera_embedding
        return self.perceiver(tokens)  # (B, M, D)

    def predict_noise(
        self, noisy_actions: torch.Tensor, timesteps: torch.Tensor, cond: torch.Tensor, batch: dict[str, Any]
    ) -> torch.Tensor:
        """Proprioception (B, T_o, 10), clean, is prefixed to the noisy actions (B, T_a, 10); the
        prediction on the prefix is dropped so the loss covers the T_a action steps only."""
        if not self.proprio_prefix:
            return self.noise_predictor(noisy_actions, timesteps, cond)
        proprio = batch[K.PROPRIO].to(noisy_actions.dtype)
        sample = torch.cat([proprio, noisy_actions], dim=1)  # (B, T_o + T_a, 10)
        return self.noise_predictor(sample, timesteps, cond)[:, self.obs_horizon :]

    def encoder_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.encoder.parameters() if p.requires_grad]

    def referenced_state_keys(self) -> set[str]:
        if not (self.uses_dinov2 and self.encoder.pretrained):
            return set()  # random-init weights (tests, presets, ResNet): saved to be reproduced
        return {f"encoder.{name}" for name, p in self.encoder.named_parameters() if not p.requires_grad}

    def prepare_for_inference(self, merge_lora: bool = True) -> None:
        """The token cache (`DiffusionPolicy.prepare_for_inference`), and with ``merge_lora`` each camera's
        LoRA merged into its own copy of the base: no LoRA branch, one more copy of the base (1.2 GB for
        DINOv2-L in float32), one encoder call per camera. Without: one shared base, all cameras' new
        frames in one call through their adapters."""
        super().prepare_for_inference()
        if self.uses_dinov2 and merge_lora:
            self.encoder.merge_adapters()
