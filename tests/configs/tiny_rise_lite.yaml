# The smallest RISE-lite that exercises every code path, for tests
# (compose after experiments/transport.yaml and experiments/methods/rise_lite.yaml).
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
    image_size: 32
    resize_size: 32
    point_channels: [16, 32, 32, 32]
    token_dim: 32
    transformer_heads: 2
    encoder_layers: 1
    ff_dim: 64
    unet_down_dims: [16, 32]
    unet_step_embed_dim: 16
    warmup_steps: 2
    num_inference_steps: 4
