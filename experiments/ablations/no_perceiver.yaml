# Ablation "- Causal Obs. Perceiver" (paper, ablation table, row 3), on top of "- Attn-UNet": each
# frame's DINOv2 tokens are averaged (one token per camera and step, 2 x 4 x 512 = 4096 features for the
# FiLM UNet) instead of being compressed by the causal perceiver. DINOv2 + LoRA, T_o 4 and the proprio
# prefix stay. Self-contained (repeats no_attn_unet's lines). Compose on a CAGE config:
#   cage fit --config experiments/transport.yaml --config experiments/ablations/no_perceiver.yaml
model:
  init_args:
    denoiser: film_unet
    unet_kernel_size: 5
    unet_step_embed_dim: 128
    compressor: average
