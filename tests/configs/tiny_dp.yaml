# The smallest DP that exercises every code path, for tests
# (compose after experiments/transport.yaml and experiments/methods/dp.yaml).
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
    image_size: 56  # a 2 x 2 feature map after the ResNet's stride 32
    resize_size: 64
    resnet: resnet18
    feature_dim: 16
    unet_down_dims: [16, 32, 64]
    unet_step_embed_dim: 16
    warmup_steps: 2
    num_inference_steps: 4
