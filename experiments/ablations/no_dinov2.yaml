# Ablation "- DINOv2" (paper, ablation table, row 4), on top of "- Causal Obs. Perceiver": Diffusion
# Policy's encoder (ResNet-50 from scratch, GroupNorm, spatial softmax, one 512-d feature per camera and
# frame) instead of DINOv2 + LoRA. Per the table's footnote it is still not DP: T_o = 4 (not 2), T_a = 20
# and the proprioception prefix are kept ("a strictly aligned T_o = 4 and T_a = 20 version of DP",
# appendix). Self-contained (repeats the earlier rows' lines). Compose on a CAGE config:
#   cage fit --config experiments/transport.yaml --config experiments/ablations/no_dinov2.yaml
model:
  init_args:
    denoiser: film_unet
    unet_kernel_size: 5
    unet_step_embed_dim: 128
    compressor: average
    encoder: resnet
    resnet: resnet50
