# A small RISE-lite that trains on 2 CPU cores: same classes, a 64 x 64-point cloud, narrow point
# encoder, 2-layer transformer and narrow FiLM UNet. The trainer and data keys are those of
# presets/cpu.yaml. Compose after the method config:
#   --config experiments/transport.yaml --config experiments/methods/rise_lite.yaml \
#   --config experiments/presets/cpu_rise_lite.yaml
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  # 15 epochs of make demo's 100 demonstrations (90 train episodes, 486 steps an epoch at batch 16): 7,290
  # steps in 38 minutes on 2 cores; the guard is make demo's.
  max_epochs: 15
  max_time: "00:00:45:00"
  check_val_every_n_epoch: 5
  log_every_n_steps: 5
data:
  batch_size: 16
  num_workers: 0
model:
  init_args:
    image_size: 64
    resize_size: 64
    point_channels: [32, 64, 128, 128]
    token_dim: 128
    transformer_heads: 4
    encoder_layers: 2
    ff_dim: 512
    unet_down_dims: [64, 128]
    unet_step_embed_dim: 64
    warmup_steps: 50
