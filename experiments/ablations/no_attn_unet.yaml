# Ablation "- Attn-UNet" (paper, ablation table, row 2): CAGE with Diffusion Policy's FiLM
# ConditionalUnet1D (kernel 5, step embedding 128, as DP) conditioned on the flattened perceiver tokens
# (T_o x 512 = 2048) instead of the Attn-UNet. Encoder, perceiver, T_o, T_a and the proprio prefix stay.
# Compose on a CAGE config:
#   cage fit --config experiments/transport.yaml --config experiments/ablations/no_attn_unet.yaml
model:
  init_args:
    denoiser: film_unet
    unet_kernel_size: 5
    unet_step_embed_dim: 128
