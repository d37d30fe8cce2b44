# The smallest CAGE that exercises every code path, for tests (compose after experiments/transport.yaml).
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 1
  enable_progress_bar: false
  enable_model_summary: false
  log_every_n_steps: 1
data:
  batch_size: 4
  num_workers: 0
model:
  init_args:
    image_size: 28
    resize_size: 32
    backbone: vits14
    backbone_overrides:
      hidden_size: 32
      num_hidden_layers: 2
      num_attention_heads: 2
      image_size: 28
    token_dim: 32
    lora_rank: 4
    lora_alpha: 4
    perceiver_layers: 1
    perceiver_heads: 2
    unet_down_dims: [16, 32, 64]
    unet_heads: 2
    unet_step_embed_dim: 32
    warmup_steps: 2
    num_inference_steps: 4
